"""Triton kernels of the ``triton`` backend, compiled on first use (Triton is imported only then).

``gather_gemm``: one program per tile of output rows x output columns walks the K offsets of
its rows' neighbour table; an offset no row of the tile uses is skipped; per offset and block of
input channels it loads the neighbours' rows (absent ones as zeros) and accumulates their product
with the weight in fp32; the tile is written once: no atomics, no product buffer.
``weight_grad``: one program per (offset, weight tile, split of the offset's pairs) sums
``x[in]^T @ g[out]`` over its pairs into its own fp32 partial; the partials are summed after."""
from __future__ import annotations

import os
from typing import Dict

_built: Dict[bool, object] = {}


def interpreting() -> bool:
    """Whether Triton runs in its interpreter (``TRITON_INTERPRET=1``: CPU tensors, numpy)."""
    return os.environ.get("TRITON_INTERPRET", "0").strip().lower() in ("1", "true", "on", "yes")


def kernels():
    """(gather_gemm, weight_grad) as Triton JIT functions, interpreted or compiled."""
    mode = interpreting()
    got = _built.get(mode)
    if got is None:
        got = _built[mode] = _build()
    return got


def _build():
    import triton
    import triton.language as tl

    @triton.jit
    def gather_gemm(table, x, w, bias, out, n_out, n_k, cin, cout,
                    stride_t, stride_x, stride_wk, stride_wc, stride_o,
                    HAS_BIAS: tl.constexpr, BM: tl.constexpr, BN: tl.constexpr,
                    BK: tl.constexpr, PRECISION: tl.constexpr):
        rows = tl.program_id(0) * BM + tl.arange(0, BM)
        cols = tl.program_id(1) * BN + tl.arange(0, BN)
        row_ok = rows < n_out
        col_ok = cols < cout
        rows64 = rows.to(tl.int64)
        acc = tl.zeros((BM, BN), dtype=tl.float32)
        for k in range(0, n_k):
            nb = tl.load(table + rows64 * stride_t + k, mask=row_ok, other=-1)
            if tl.max(nb, axis=0) >= 0:  # some row of the tile has this neighbour
                has = nb >= 0
                base = nb.to(tl.int64) * stride_x
                for c0 in range(0, cin, BK):
                    cs = c0 + tl.arange(0, BK)
                    c_ok = cs < cin
                    a = tl.load(x + base[:, None] + cs[None, :],
                                mask=has[:, None] & c_ok[None, :], other=0.0)
                    b = tl.load(w + k * stride_wk + cs[:, None] * stride_wc + cols[None, :],
                                mask=c_ok[:, None] & col_ok[None, :], other=0.0)
                    acc = tl.dot(a, b, acc, input_precision=PRECISION)
        if HAS_BIAS:
            acc += tl.load(bias + cols, mask=col_ok, other=0.0).to(tl.float32)[None, :]
        tl.store(out + rows64[:, None] * stride_o + cols[None, :],
                 acc.to(out.dtype.element_ty), mask=row_ok[:, None] & col_ok[None, :])

    @triton.jit
    def weight_grad(in_idx, out_idx, bounds, x, g, partial, cin, cout, n_k, per_split,
                    stride_x, stride_g,
                    BP: tl.constexpr, BM: tl.constexpr, BN: tl.constexpr,
                    PRECISION: tl.constexpr):
        k = tl.program_id(0)
        tiles_n = tl.cdiv(cout, BN)
        tm = tl.program_id(1) // tiles_n
        tn = tl.program_id(1) % tiles_n
        split = tl.program_id(2)
        start = tl.load(bounds + k)
        end = tl.load(bounds + k + 1)
        lo = start + split * per_split
        hi = tl.minimum(lo + per_split, end)
        ci = tm * BM + tl.arange(0, BM)
        co = tn * BN + tl.arange(0, BN)
        ci_ok = ci < cin
        co_ok = co < cout
        acc = tl.zeros((BM, BN), dtype=tl.float32)
        for p0 in range(lo, hi, BP):
            ps = p0 + tl.arange(0, BP)
            p_ok = ps < hi
            i_rows = tl.load(in_idx + ps, mask=p_ok, other=0).to(tl.int64)
            o_rows = tl.load(out_idx + ps, mask=p_ok, other=0).to(tl.int64)
            a = tl.load(x + i_rows[None, :] * stride_x + ci[:, None],
                        mask=ci_ok[:, None] & p_ok[None, :], other=0.0)
            b = tl.load(g + o_rows[:, None] * stride_g + co[None, :],
                        mask=p_ok[:, None] & co_ok[None, :], other=0.0)
            acc = tl.dot(a, b, acc, input_precision=PRECISION)
        dst = partial + ((split * n_k + k) * cin + ci.to(tl.int64))[:, None] * cout + co[None, :]
        tl.store(dst, acc, mask=ci_ok[:, None] & co_ok[None, :])

    return gather_gemm, weight_grad
