"""The ``triton`` backend (CUDA): output-stationary gather-GEMM over the map's neighbour table.

Forward: ``out = gather_gemm(out_t, x, W)``; input gradient: the same kernel over the transposed
table with ``W^T``; weight gradient: per offset, split over its pairs into fp32 partials (no
atomics). fp32 runs without TF32 unless ``torch.backends.cuda.matmul.allow_tf32`` is set, so it
matches the ``torch`` backend to fp32 rounding; fp16 / bf16 accumulate in fp32 and round once.
1 x 1 layers (one GEMM, nothing to gather) run on ``torch``.

With ``TRITON_INTERPRET=1`` (set before triton is first imported) the kernels run in Triton's
interpreter on CPU tensors (fp32 and fp16; its bf16 dot is unsupported): how CI without a GPU
tests them."""
from __future__ import annotations

from typing import Optional, Tuple

import torch

from ..kernel_map import KernelMap
from .tables import neighbour_tables
from .triton_kernels import interpreting, kernels

_DTYPES = (torch.float32, torch.float16, torch.bfloat16)
_INTERPRETED_DTYPES = (torch.float32, torch.float16)
ROWS = 64  # output rows per program (the interpreter: INTERPRETED_ROWS, fewer programs)
INTERPRETED_ROWS = 512
PAIRS = 32  # pairs per step of the weight gradient
PARTIAL_ELEMENTS = 1 << 24  # fp32 partial sums of the weight gradient at most (64 MB)
PAIRS_PER_SPLIT = 4096  # the weight gradient gives each program about this many pairs

_import_error: Optional[str] = None


def _triton_importable() -> bool:
    global _import_error
    if _import_error is None:
        try:
            import triton  # noqa: F401 - importable is all that is asked here
            _import_error = ""
        except Exception as e:  # noqa: BLE001 - not installed or broken: the backend is absent
            _import_error = f"{type(e).__name__}: {e}"
    return not _import_error


def failure() -> Optional[str]:
    """Why Triton cannot be used here (None: it can)."""
    if _triton_importable():
        return None if (interpreting() or torch.cuda.is_available()) else "no CUDA device"
    return _import_error


def _pow2(n: int, lo: int, hi: int) -> int:
    return max(lo, min(hi, 1 << max(n - 1, 0).bit_length()))


def _precision(dtype: torch.dtype) -> str:
    if dtype == torch.float32 and torch.backends.cuda.matmul.allow_tf32 and not interpreting():
        return "tf32"
    return "ieee"


def _device_bounds(kmap: KernelMap, device: torch.device) -> torch.Tensor:
    return kmap.derived(("triton-bounds", str(device)),
                        lambda: neighbour_tables(kmap).bounds.to(device))


def gather_gemm(table: torch.Tensor, x: torch.Tensor, w: torch.Tensor,
                bias: Optional[torch.Tensor]) -> torch.Tensor:
    """out[o] = bias + sum_k x[table[o, k]] @ w[k] over the entries >= 0 ([N_out, Cout])."""
    kernel, _ = kernels()
    n_out, n_k = table.shape
    cin, cout = w.shape[1], w.shape[2]
    out = torch.empty(n_out, cout, dtype=x.dtype, device=x.device)
    if n_out == 0:
        return out
    rows = INTERPRETED_ROWS if interpreting() else ROWS
    bn, bk = _pow2(cout, 16, 128), _pow2(cin, 16, 32)
    grid = (-(-n_out // rows), -(-cout // bn))
    b = bias if bias is not None else w  # any pointer: unused when HAS_BIAS is off
    kernel[grid](table, x, w, b, out, n_out, n_k, cin, cout,
                 table.stride(0), x.stride(0), w.stride(0), w.stride(1), out.stride(0),
                 HAS_BIAS=bias is not None, BM=rows, BN=bn, BK=bk,
                 PRECISION=_precision(x.dtype))
    return out


def weight_grad(kmap: KernelMap, x: torch.Tensor, g: torch.Tensor, n_k: int) -> torch.Tensor:
    """dW[k] = x[in_idx_k]^T @ g[out_idx_k] over the pairs of each offset ([K, Cin, Cout] fp32)."""
    _, kernel = kernels()
    cin, cout = x.shape[1], g.shape[1]
    most = max(kmap.counts, default=0)
    splits = max(1, min(-(-most // PAIRS_PER_SPLIT),
                        PARTIAL_ELEMENTS // max(n_k * cin * cout, 1)))
    per_split = -(-most // splits)
    per_split = -(-per_split // PAIRS) * PAIRS  # a multiple of the pairs of one step
    partial = torch.zeros(splits, n_k, cin, cout, dtype=torch.float32, device=x.device)
    bm, bn = _pow2(cin, 16, 64), _pow2(cout, 16, 64)
    grid = (n_k, -(-cin // bm) * -(-cout // bn), splits)
    kernel[grid](kmap.in_idx, kmap.out_idx, _device_bounds(kmap, x.device), x, g, partial,
                 cin, cout, n_k, per_split, x.stride(0), g.stride(0),
                 BP=PAIRS, BM=bm, BN=bn, PRECISION=_precision(x.dtype))
    return partial.sum(0)


class TritonBackend:
    """CUDA (or Triton's interpreter on CPU), fp32 / fp16 / bf16; 1 x 1 layers run on torch."""

    name = "triton"

    def __init__(self, fallback) -> None:
        self.fallback = fallback

    def available(self) -> bool:
        return failure() is None

    def supports(self, device: torch.device, dtype: torch.dtype) -> bool:
        if not _triton_importable():
            return False
        if interpreting():
            return device.type == "cpu" and dtype in _INTERPRETED_DTYPES
        return device.type == "cuda" and dtype in _DTYPES and torch.cuda.is_available()

    @staticmethod
    def _fused(weight: torch.Tensor, kmap: KernelMap) -> bool:
        return weight.shape[0] > 1 and kmap.num_pairs > 0

    def forward(self, feats: torch.Tensor, weight: torch.Tensor, kmap: KernelMap,
                bias: Optional[torch.Tensor]) -> torch.Tensor:
        if not self._fused(weight, kmap):
            return self.fallback.forward(feats, weight, kmap, bias)
        b = None if bias is None else bias.reshape(-1).contiguous()
        return gather_gemm(neighbour_tables(kmap).out_t, feats.contiguous(),
                           weight.contiguous(), b)

    def backward(self, grad_out: torch.Tensor, feats: torch.Tensor, weight: torch.Tensor,
                 kmap: KernelMap, need_x: bool, need_w: bool,
                 weight_dtype: torch.dtype) -> Tuple[Optional[torch.Tensor], Optional[torch.Tensor]]:
        if not self._fused(weight, kmap):
            return self.fallback.backward(grad_out, feats, weight, kmap, need_x, need_w,
                                          weight_dtype)
        grad_x = grad_w = None
        if need_x:
            grad_x = gather_gemm(neighbour_tables(kmap).in_t, grad_out,
                                 weight.transpose(1, 2).contiguous(), None)
        if need_w:
            grad_w = weight_grad(kmap, feats.contiguous(), grad_out,
                                 weight.shape[0]).to(weight_dtype)
        return grad_x, grad_w
