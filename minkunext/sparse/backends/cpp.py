"""The ``cpp`` backend (CPU): an output-stationary fused gather-GEMM-scatter in C++ (csrc/).

Per block of output rows and offset it gathers the rows that have a neighbour into a cache-sized
buffer, multiplies them by the offset's weight and adds them to the block's fp32 accumulator,
written once; one parallel region a layer, blocks taken from a shared counter. The input gradient
is the same kernel over the transposed neighbour table, the weight gradient a GEMM per chunk of
pairs into per-thread sums. bf16 / fp16 features are computed in fp32 and rounded once.

Built on first use with ``torch.utils.cpp_extension.load`` into the user's cache folder (one build
per torch version and CPU); when it cannot be built the dispatcher falls back to ``torch``."""
from __future__ import annotations

import hashlib
import logging
import os
import platform
from pathlib import Path
from typing import Optional, Tuple

import torch

from ..kernel_map import KernelMap
from . import limits
from .tables import neighbour_tables

log = logging.getLogger("minkunext.sparse")

_SOURCE = Path(__file__).resolve().parent.parent / "csrc" / "sparse_conv.cpp"
_DTYPES = (torch.float32, torch.bfloat16, torch.float16)
_module = None
_failed: Optional[str] = None
WEIGHT_CHUNK = 256  # pairs per weight-gradient GEMM
# The BLAS sgemm torch links (MKL on x86): forward / input-gradient GEMMs whose reduction has at
# least BLAS_MIN_K channels, and every weight-gradient GEMM; 0: ATen's brgemm throughout.
BLAS_MIN_K = 128
WEIGHT_GRAD_BLAS = True
# bf16 on the CPU's matrix units (AMX) where it has them: weights rounded to bf16 and packed,
# rows kept in bf16; False: bf16 rows are computed in fp32 (every CPU).
AMX = True


def cache_dir() -> Path:
    """Where builds are kept: $MINKUNEXT_CACHE, else $XDG_CACHE_HOME/minkunext, else ~/.cache."""
    root = os.environ.get("MINKUNEXT_CACHE")
    if root:
        return Path(root) / "cpp"
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "minkunext" / "cpp"


def _cpu_flags() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith(("flags", "Features")):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def build_name() -> str:
    """Name of this build: the source, torch version and CPU ISA in a short hash."""
    h = hashlib.sha256()
    h.update(_SOURCE.read_bytes())
    h.update(torch.__version__.encode())
    h.update(_cpu_flags().encode())
    tv = torch.__version__.split("+")[0].replace(".", "_")
    return f"minkunext_sparse_t{tv}_{h.hexdigest()[:12]}"


def load():
    """The compiled module (built once, then loaded from the cache), or None when it cannot be
    built; the reason is logged once and kept in ``failure()``."""
    global _module, _failed
    if _module is not None or _failed is not None:
        return _module
    try:
        from torch.utils.cpp_extension import load as jit_load
        name = build_name()
        out = cache_dir() / name
        out.mkdir(parents=True, exist_ok=True)
        if not any(out.glob(name + "*.so")):
            log.warning("minkunext: building the C++ sparse-convolution kernel once (about a "
                        "minute) into %s", out)
        flags = ["-O3"] + (["-march=native"] if platform.machine() in ("x86_64", "AMD64") else [])
        _module = jit_load(name=name, sources=[str(_SOURCE)], extra_cflags=flags,
                           build_directory=str(out), verbose=False)
    except Exception as e:  # noqa: BLE001 - no compiler, no headers, a failed build: fall back
        _failed = f"{type(e).__name__}: {str(e).strip().splitlines()[-1] if str(e).strip() else ''}"
        log.warning("minkunext: the C++ sparse-convolution kernel is unavailable (%s); using the "
                    "torch backend", _failed)
    return _module


def failure() -> Optional[str]:
    """Why the build failed (None: not tried or built)."""
    return _failed


def amx_bf16() -> bool:
    """Whether the kernel runs bf16 on this CPU's matrix units (False where it cannot be built)."""
    return load() is not None and bool(_module.amx_bf16())


def _block(cin: int) -> int:
    return 128 if cin <= 64 else 256


_TILE = 256  # output columns per work item


FUSE_ALL = False  # tests: every layer the kernel can take runs on it
DIRECT_CIN = 4  # inputs of at most this many channels: the kernel's multiply-add (csrc kDirect)
FUSE_DIRECT = True  # ... which runs them (the stem) instead of torch's dense table
FUSE_MAX_MACS = 64 * 256  # k3 layers of at most cin x cout weights an offset run fused


def _fused(weight: torch.Tensor, kmap: KernelMap, op: str = "fwd",
           dtype: torch.dtype = torch.float32) -> bool:
    """Whether the fused kernel runs ``op`` (``fwd``, ``dx``: the input gradient, ``dw``: the
    weight gradient) of a layer computed in ``dtype``; the rest runs on torch, which was as fast
    or faster there (docs/performance.md). fp32 (and bf16 without AMX): every op of the stem
    (inputs of at most DIRECT_CIN channels) and of the k3 layers of at most FUSE_MAX_MACS weights
    an offset (32->128, 128->32, 64->256). bf16 on AMX: see ``_fused_amx``."""
    k, cin, cout = weight.shape
    if kmap.num_pairs == 0:
        return False
    if dtype == torch.bfloat16 and AMX and not FUSE_ALL and amx_bf16():
        return _fused_amx(k, cin, cout, op)
    if FUSE_DIRECT and k > 1 and cin <= DIRECT_CIN:
        return True
    if limits._uses_table(weight):
        return False
    return FUSE_ALL or (k == 27 and cin * cout <= FUSE_MAX_MACS)


AMX_MAX_MACS = 192 * 768  # bf16 on AMX: k3 gathered GEMMs of at most this many weights ...
AMX_MAX_CIN = 512  # ... and at most this many input channels run fused


def _fused_amx(k: int, cin: int, cout: int, op: str) -> bool:
    """bf16 on AMX: the forward and input gradient of the k3 layers whose gathered GEMM (cin ->
    cout forward, cout -> cin for the input gradient) has at most AMX_MAX_MACS weights and
    AMX_MAX_CIN inputs; the weight gradient, the stem, k1, strided and transposed layers on torch
    (its bf16 GEMMs were faster on them)."""
    if k != 27 or op == "dw":
        return False
    gin = cin if op == "fwd" else cout
    return cin * cout <= AMX_MAX_MACS and gin <= AMX_MAX_CIN


class CppBackend:
    """CPU, fp32 / bf16 / fp16; the layers ``_fused`` leaves out run on ``torch``."""

    name = "cpp"

    def __init__(self, fallback) -> None:
        self.fallback = fallback

    def available(self) -> bool:
        return load() is not None

    def supports(self, device: torch.device, dtype: torch.dtype) -> bool:
        return device.type == "cpu" and dtype in _DTYPES and self.available()

    def forward(self, feats: torch.Tensor, weight: torch.Tensor, kmap: KernelMap,
                bias: Optional[torch.Tensor]) -> torch.Tensor:
        if not _fused(weight, kmap, "fwd", feats.dtype):
            return self.fallback.forward(feats, weight, kmap, bias)
        out_t, _, ident, _ = neighbour_tables(kmap)
        b = torch.empty(0) if bias is None else bias.reshape(-1).float().contiguous()
        return _module.gather_gemm(out_t, ident, feats.contiguous(), weight.float().contiguous(),
                                   b, _block(weight.shape[1]), _TILE, BLAS_MIN_K, AMX)

    def backward(self, grad_out: torch.Tensor, feats: torch.Tensor, weight: torch.Tensor,
                 kmap: KernelMap, need_x: bool, need_w: bool,
                 weight_dtype: torch.dtype) -> Tuple[Optional[torch.Tensor], Optional[torch.Tensor]]:
        fx = need_x and _fused(weight, kmap, "dx", grad_out.dtype)
        fw = need_w and _fused(weight, kmap, "dw", grad_out.dtype)
        if not (fx or fw):
            return self.fallback.backward(grad_out, feats, weight, kmap, need_x, need_w,
                                          weight_dtype)
        grad_x = grad_w = None
        if need_x and not fx or need_w and not fw:  # the ops the kernel leaves to torch
            grad_x, grad_w = self.fallback.backward(grad_out, feats, weight, kmap,
                                                    need_x and not fx, need_w and not fw,
                                                    weight_dtype)
        _, in_t, ident, bounds = neighbour_tables(kmap)
        if fx:
            wt = weight.float().transpose(1, 2).contiguous()
            grad_x = _module.gather_gemm(in_t, ident, grad_out, wt, torch.empty(0),
                                         _block(weight.shape[2]), _TILE, BLAS_MIN_K, AMX)
        if fw:
            grad_w = _module.weight_grad(kmap.in_idx, kmap.out_idx, bounds, feats.contiguous(),
                                         grad_out, WEIGHT_CHUNK, WEIGHT_GRAD_BLAS, AMX
                                         ).to(weight_dtype)
        return grad_x, grad_w
