"""Feature-wise modules that keep the cells, concatenation, and per-item global pooling."""
from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from .tensor import SparseTensor


class BatchNorm(nn.Module):
    """BatchNorm over all cells of the batch (``torch.nn.BatchNorm1d`` on the features)."""

    def __init__(self, num_features: int, eps: float = 1e-5, momentum: float = 0.1):
        super().__init__()
        self.bn = nn.BatchNorm1d(num_features, eps=eps, momentum=momentum)

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace(self.bn(x.feats))


class LayerNorm(nn.Module):
    """LayerNorm of each cell over its channels (eps 1e-6, learnable ``weight`` and ``bias``)."""

    def __init__(self, num_features: int, eps: float = 1e-6):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(num_features))
        self.bias = nn.Parameter(torch.zeros(num_features))

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace(F.layer_norm(x.feats, (x.num_channels,), self.weight, self.bias, self.eps))


class ReLU(nn.Module):
    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace(F.relu(x.feats))


class GELU(nn.Module):
    """Exact (erf) GELU."""

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace(F.gelu(x.feats))


def cat(a: SparseTensor, b: SparseTensor) -> SparseTensor:
    """Channel concatenation ``[a, b]`` of two tensors on the same cells."""
    if a.cset is not b.cset:
        if a.cset.manager is not b.cset.manager or not torch.equal(a.coords, b.coords):
            raise ValueError("cat: the two tensors are not on the same cells")
    return a.replace(torch.cat([a.feats, b.feats], 1))


def _batch_counts(x: SparseTensor) -> torch.Tensor:
    return torch.bincount(x.coords[:, 0], minlength=x.batch_size)[: x.batch_size]


def global_avg_pool(x: SparseTensor) -> torch.Tensor:
    """Mean of the features of each batch item -> [batch_size, C] (zeros for an empty item)."""
    b = x.coords[:, 0]
    total = x.feats.new_zeros(x.batch_size, x.num_channels).index_add(0, b, x.feats)
    counts = _batch_counts(x).clamp(min=1).to(x.feats.dtype)
    return total / counts[:, None]


def global_max_pool(x: SparseTensor) -> torch.Tensor:
    """Max of the features of each batch item -> [batch_size, C] (zeros for an empty item)."""
    b = x.coords[:, 0]
    idx = b[:, None].expand_as(x.feats)
    out = x.feats.new_zeros(x.batch_size, x.num_channels)
    return out.scatter_reduce(0, idx, x.feats, "amax", include_self=False)


class GlobalAvgPool(nn.Module):
    def forward(self, x: SparseTensor) -> torch.Tensor:
        return global_avg_pool(x)


class GlobalMaxPool(nn.Module):
    def forward(self, x: SparseTensor) -> torch.Tensor:
        return global_max_pool(x)
