"""Which implementation runs a sparse convolution: one choice per device and dtype.

Backends: ``torch`` (plain PyTorch, the reference and the fallback, every device), ``cpp`` (a
fused C++ kernel for the CPU, built on first use; needs a C++ compiler), ``triton`` (a fused
Triton kernel for CUDA; needs the ``triton`` package). ``auto`` picks ``torch``: as measured
(docs/performance.md, "Sparse backends side by side"), ``cpp`` is faster on the narrow k3 layers
and no faster on the whole network, whose wide layers run at the GEMM rate on both, so it is
opt-in; ``triton`` has not been timed on a GPU yet (``benchmarks/gpu.sh``), so it is opt-in too. Choose
with the environment variable ``MINKUNEXT_SPARSE_BACKEND=torch|cpp|triton|auto`` or
``set_backend`` /
``use_backend``; a named backend that cannot run a device / dtype falls back to ``torch`` (said
once in the log). The choice is logged once per process and device / dtype."""
from __future__ import annotations

import contextlib
import logging
import os
from typing import Dict, Iterator, List, Optional, Tuple

import torch

from .cpp import CppBackend
from .torch_backend import TorchBackend
from .triton_backend import TritonBackend

log = logging.getLogger("minkunext.sparse")

BACKENDS = ("auto", "torch", "cpp", "triton")
_TORCH = TorchBackend()
_CPP = CppBackend(_TORCH)
_TRITON = TritonBackend(_TORCH)
_BY_NAME = {"torch": _TORCH, "cpp": _CPP, "triton": _TRITON}
_override: Optional[str] = None
_chosen: Dict[Tuple[str, str, torch.dtype], object] = {}


def _dtype_name(dtype: torch.dtype) -> str:
    return str(dtype).replace("torch.", "")


def _check(name: str, where: str) -> str:
    name = name.strip().lower()
    if name not in BACKENDS:
        raise ValueError(f"{where}: unknown sparse backend {name!r}; choose from "
                         f"{', '.join(BACKENDS)}")
    return name


def requested() -> str:
    """The backend asked for: ``set_backend`` / ``use_backend``, else the environment, else auto."""
    if _override is not None:
        return _override
    env = os.environ.get("MINKUNEXT_SPARSE_BACKEND")
    return _check(env, "MINKUNEXT_SPARSE_BACKEND") if env else "auto"


def set_backend(name: Optional[str]) -> None:
    """Use backend ``name`` from now on (None: back to the environment / auto)."""
    global _override
    _override = None if name is None else _check(name, "set_backend")
    _chosen.clear()


@contextlib.contextmanager
def use_backend(name: str) -> Iterator[None]:
    """Run the block with backend ``name``."""
    global _override
    before = _override
    set_backend(name)
    try:
        yield
    finally:
        _override = before
        _chosen.clear()


def _auto(device: torch.device, dtype: torch.dtype):  # noqa: ARG001 - see the module docstring
    return _TORCH


def backend_for(device: torch.device, dtype: torch.dtype):
    """The backend that runs convolutions on ``device`` in ``dtype``."""
    want = requested()
    key = (want, device.type, dtype)
    got = _chosen.get(key)
    if got is None:
        if want == "auto":
            got = _auto(device, dtype)
        else:
            got = _BY_NAME[want]
            if not got.supports(device, dtype):
                log.warning("minkunext: sparse backend %s cannot run %s %s; using torch", want,
                            device.type, _dtype_name(dtype))
                got = _TORCH
        log.info("minkunext: sparse backend %s (%s, %s)", got.name, device.type,
                 _dtype_name(dtype))
        _chosen[key] = got
    return got


def describe(device: torch.device, dtype: torch.dtype) -> str:
    """``"cpp (cpu, float32)"``: the backend that runs ``device`` / ``dtype``, for a log line."""
    return f"{backend_for(device, dtype).name} ({device.type}, {_dtype_name(dtype)})"


def used() -> Dict[str, str]:
    """The backends this process has run so far: ``{"cpu float32": "cpp", ...}``."""
    return {f"{dev} {_dtype_name(dt)}": b.name for (_, dev, dt), b in _chosen.items()}


def available() -> List[str]:
    """Backends that can run here (``cpp`` after building it once; ``triton`` with CUDA or its
    interpreter)."""
    return [n for n, b in _BY_NAME.items() if n == "torch" or b.available()]


__all__ = ["BACKENDS", "available", "backend_for", "describe", "requested", "set_backend",
           "use_backend", "used"]
