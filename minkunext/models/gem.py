"""Generalised-mean (GeM) pooling of a SparseTensor, one descriptor per batch item."""
from __future__ import annotations

import math

import torch
from torch import nn
from torch.autograd.function import once_differentiable
from torch.nn import functional as F

from ..sparse import SparseTensor
from ..sparse.nn import batch_count_list, batch_segments, row_blocks

# Inference raises and sums rows in blocks of at most this many elements (cache-sized temporaries
# instead of three full-size copies of the features).
_BLOCK_ELEMENTS = 1 << 18


def _compute_dtype(feats: torch.Tensor) -> torch.dtype:
    """What GeM raises and sums in: fp32 for fp16 / bf16 features, else their own dtype."""
    return torch.float32 if feats.dtype in (torch.float16, torch.bfloat16) else feats.dtype


def _row_blocks(seg: torch.Tensor):
    """(start, stop) over the rows of ``seg``: cache-sized blocks on the CPU, one block elsewhere."""
    n, c = seg.shape
    return row_blocks(n, c, _BLOCK_ELEMENTS if seg.device.type == "cpu" else max(n * c, 1))


class _ClampPowMean(torch.autograd.Function):
    """Per segment (the rows of one batch item): the mean over its rows of ``clamp(x, eps) ** p``
    -> [segments, C], for a learnable scalar ``p``, computed in ``dtype`` (fp32 for bf16 / fp16
    rows). Block by block of rows: no full-size temporary but the powers, which backward reuses
    (one pow forward, one log backward; the per-row gradient of a mean is one row per item)."""

    @staticmethod
    def forward(ctx, p: torch.Tensor, eps: float, dtype: torch.dtype,
                *segs: torch.Tensor) -> torch.Tensor:
        powers, means = [], []
        for seg in segs:
            y = seg.new_empty(seg.shape, dtype=dtype)
            total = y.new_zeros(seg.shape[1])
            for s, e in _row_blocks(seg):
                torch.pow(seg[s:e].to(dtype).clamp(min=eps), p, out=y[s:e])
                total += y[s:e].sum(0)
            means.append(total / max(seg.shape[0], 1))
            powers.append(y)
        ctx.eps, ctx.dtype, ctx.num = eps, dtype, len(segs)
        ctx.save_for_backward(p, *segs, *powers)
        return torch.stack(means)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: torch.Tensor):
        p, *rest = ctx.saved_tensors
        segs, powers = rest[:ctx.num], rest[ctx.num:]
        need_p = ctx.needs_input_grad[0]
        grad_p = torch.zeros((), dtype=ctx.dtype, device=grad.device) if need_p else None
        grads = []
        for i, (seg, y) in enumerate(zip(segs, powers)):
            need_x = ctx.needs_input_grad[3 + i]
            g = grad[i].to(ctx.dtype) / max(seg.shape[0], 1)  # d mean / d row: the same every row
            gx = torch.empty_like(seg) if need_x else None
            ylog = y.new_zeros(seg.shape[1]) if need_p else None
            for s, e in _row_blocks(seg):
                xb = seg[s:e].to(ctx.dtype)
                if need_p:
                    ylog += (y[s:e] * xb.clamp(min=ctx.eps).log_()).sum(0)
                if need_x:  # p x^(p-1) = p y / x where x > eps; 0 where clamped (y / inf)
                    gx[s:e] = torch.div(y[s:e], F.threshold(xb, ctx.eps, math.inf)).mul_(g * p)
            if need_p:
                grad_p += (ylog * g).sum()
            grads.append(gx)
        if need_p:
            grad_p = grad_p.to(p.dtype).reshape(p.shape)
        return (grad_p, None, None, *grads)


class GeM(nn.Module):
    """``(mean over cells of clamp(x, eps)^p)^(1/p)`` per batch item, ``p`` learnable (initial 3).

    x^p and its mean are computed in fp32 for fp16 / bf16 features (x^3 overflows fp16 past
    about 40), with or without ``torch.autocast``: descriptors are fp32 (float64 stays float64)."""

    def __init__(self, p: float = 3.0, eps: float = 1e-6):
        super().__init__()
        self.p = nn.Parameter(torch.ones(1) * p)
        self.eps = eps

    def forward(self, x: SparseTensor) -> torch.Tensor:
        counts = batch_count_list(x)
        if 0 in counts:
            empty = [i for i, n in enumerate(counts) if n == 0]
            raise ValueError(f"batch items {empty} have no cells: a descriptor of nothing is "
                             "undefined (drop empty clouds before embedding)")
        feats = x.feats
        if not (torch.is_grad_enabled() and (self.p.requires_grad or feats.requires_grad)):
            return self._inference(x, float(self.p))
        dtype = _compute_dtype(feats)
        p = self.p.to(dtype)  # a bf16 model's p, raised in fp32 too
        if x.batch_size == 0:
            return feats.new_zeros(0, x.num_channels, dtype=dtype)
        means = _ClampPowMean.apply(p, self.eps, dtype, *batch_segments(x, feats))
        return means.pow(1.0 / p)

    def _inference(self, x: SparseTensor, p: float) -> torch.Tensor:
        """No gradient: per item, blocks of rows copied to the compute dtype, clamped and raised
        in place (x^3 as two multiplications) and summed; the features are never copied whole."""
        dtype = _compute_dtype(x.feats)
        means = []
        for seg in batch_segments(x, x.feats):
            total = torch.zeros(x.num_channels, dtype=dtype, device=seg.device)
            for s, e in row_blocks(seg.shape[0], x.num_channels, _BLOCK_ELEMENTS):
                b = seg[s:e].to(dtype, copy=True).clamp_(min=self.eps)
                if p == 3.0:
                    total += torch.mul(b, b).mul_(b).sum(0)
                else:
                    total += b.pow_(p).sum(0)
            means.append(total / seg.shape[0])
        return torch.stack(means).pow(1.0 / p)

    def extra_repr(self) -> str:
        return f"p={self.p.item():.4f}, eps={self.eps}"
