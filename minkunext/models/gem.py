"""Generalised-mean (GeM) pooling of a SparseTensor, one descriptor per batch item."""
from __future__ import annotations

import torch
from torch import nn

from ..sparse import SparseTensor, global_avg_pool
from ..sparse.nn import batch_count_list, batch_segments

# Inference raises and sums rows in blocks of at most this many elements (cache-sized temporaries
# instead of three full-size copies of the features).
_BLOCK_ELEMENTS = 1 << 18


class _ClampPow(torch.autograd.Function):
    """``clamp(x, eps) ** p`` for a learnable scalar ``p``: one pow forward, one log backward
    (autograd's pow would recompute x^p and x^(p-1) in backward)."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, p: torch.Tensor, eps: float) -> torch.Tensor:
        base = x.clamp(min=eps)
        y = base.pow(p)
        ctx.save_for_backward(base, y, p)
        ctx.eps = eps
        return y

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        base, y, p = ctx.saved_tensors
        gy = grad * y
        grad_x = grad_p = None
        if ctx.needs_input_grad[0]:
            grad_x = gy * p / base
            grad_x = grad_x.masked_fill_(base <= ctx.eps, 0.0) if base.numel() else grad_x
        if ctx.needs_input_grad[1]:
            grad_p = (gy * base.log()).sum().reshape(p.shape)
        return grad_x, grad_p, None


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
        if feats.dtype in (torch.float16, torch.bfloat16):
            feats = feats.float()
        p = self.p.to(feats.dtype)  # a bf16 model's p, raised in fp32 too
        powered = _ClampPow.apply(feats, p, self.eps)
        return global_avg_pool(x.replace(powered)).pow(1.0 / p)

    def _inference(self, x: SparseTensor, p: float) -> torch.Tensor:
        """No gradient: per item, blocks of rows copied to the compute dtype, clamped and raised
        in place (x^3 as two multiplications) and summed; the features are never copied whole."""
        low = x.feats.dtype in (torch.float16, torch.bfloat16)
        dtype = torch.float32 if low else x.feats.dtype
        rows = max(1, _BLOCK_ELEMENTS // max(x.num_channels, 1))
        means = []
        for seg in batch_segments(x, x.feats):
            total = torch.zeros(x.num_channels, dtype=dtype, device=seg.device)
            for s in range(0, seg.shape[0], rows):
                b = seg[s:s + rows].to(dtype, copy=True).clamp_(min=self.eps)
                if p == 3.0:
                    total += torch.mul(b, b).mul_(b).sum(0)
                else:
                    total += b.pow_(p).sum(0)
            means.append(total / seg.shape[0])
        return torch.stack(means).pow(1.0 / p)

    def extra_repr(self) -> str:
        return f"p={self.p.item():.4f}, eps={self.eps}"
