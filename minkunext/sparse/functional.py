"""Gather -> GEMM -> scatter sparse convolution in one autograd function.

The function saves only its input features and weight; backward walks the kernel map again, so no
per-offset intermediate is kept between forward and backward.
"""
from __future__ import annotations

from typing import Optional

import torch

from .kernel_map import KernelMap


# Transient gather / product buffers hold at most this many elements (rows are processed in chunks).
_CHUNK_ELEMENTS = 1 << 20


def _chunks(kmap: KernelMap, width: int):
    """(kernel index, in rows, out rows, identity) with at most _CHUNK_ELEMENTS // width rows."""
    rows = max(256, _CHUNK_ELEMENTS // max(width, 1))
    for i, in_idx, out_idx, ident in kmap.groups():
        if ident:
            yield i, in_idx, out_idx, True
            continue
        for s in range(0, in_idx.numel(), rows):
            yield i, in_idx[s:s + rows], out_idx[s:s + rows], False


def _conv_forward(feats: torch.Tensor, weight: torch.Tensor, kmap: KernelMap) -> torch.Tensor:
    width = max(weight.shape[1], weight.shape[2])
    ident = [i for i, flag in enumerate(kmap.identity) if flag and kmap.counts[i]]
    if ident:  # the centre of a submanifold conv covers every row: start from it, no zero fill
        out = torch.mm(feats, weight[ident[0]])
    else:
        out = feats.new_zeros(kmap.num_out, weight.shape[2])
    for i, in_idx, out_idx, is_ident in _chunks(kmap, width):
        if ident and i == ident[0]:
            continue
        if is_ident:
            out.addmm_(feats, weight[i])
        else:
            out.index_add_(0, out_idx, torch.mm(feats.index_select(0, in_idx), weight[i]))
    return out


class SparseConvFunction(torch.autograd.Function):
    """out[o] = sum over pairs (p, o, i) of the kernel map of feats[p] @ weight[i]."""

    @staticmethod
    def forward(ctx, feats: torch.Tensor, weight: torch.Tensor, kmap: KernelMap) -> torch.Tensor:
        ctx.save_for_backward(feats, weight)
        ctx.kmap = kmap
        return _conv_forward(feats, weight, kmap)

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor):
        feats, weight = ctx.saved_tensors
        kmap: KernelMap = ctx.kmap
        grad_out = grad_out.contiguous()
        need_x, need_w = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        grad_x: Optional[torch.Tensor] = torch.zeros_like(feats) if need_x else None
        grad_w: Optional[torch.Tensor] = torch.zeros_like(weight) if need_w else None
        for i, in_idx, out_idx, ident in _chunks(kmap, max(weight.shape[1], weight.shape[2])):
            if ident:
                g, x = grad_out, feats
            else:
                g = grad_out.index_select(0, out_idx)
                x = feats.index_select(0, in_idx) if need_w else None
            if need_w:
                grad_w[i].addmm_(x.t(), g)
            if need_x:
                if ident:
                    grad_x.addmm_(g, weight[i].t())
                else:
                    grad_x.index_add_(0, in_idx, torch.mm(g, weight[i].t()))
        return grad_x, grad_w, None


def sparse_conv(feats: torch.Tensor, weight: torch.Tensor, kmap: KernelMap) -> torch.Tensor:
    """Apply a kernel map with weights [K, Cin, Cout] to features [N_in, Cin] -> [N_out, Cout]."""
    return SparseConvFunction.apply(feats, weight, kmap)
