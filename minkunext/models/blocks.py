"""Residual blocks of sparse convolutions: MinkNeXt (with its ablation knobs), ResNet basic and
bottleneck, and the ECA basic block of MinkLoc3Dv2.

Module names follow the released code (``conv``, ``norm``, ``pwconv1``, ``norm1``, ``pwconv2``,
``norm2``, ``downsample``) so that the authors' checkpoints map key for key.
"""
from __future__ import annotations

import math

import torch
from torch import nn

from ..sparse import GELU, BatchNorm, Conv3d, LayerNorm, ReLU, SparseTensor, global_avg_pool
from ..sparse.nn import broadcast_to_cells, no_graph

ACTIVATIONS = {"relu": ReLU, "gelu": GELU}
NORMS = {"batch": BatchNorm, "layer": LayerNorm}


def make_activation(name: str, inplace: bool = False) -> nn.Module:
    """An activation by name; ``inplace``: see :class:`minkunext.sparse.nn._Activation`."""
    if name not in ACTIVATIONS:
        raise ValueError(f"activation: unknown {name!r}, expected one of {sorted(ACTIVATIONS)}")
    return ACTIVATIONS[name](inplace=inplace)


def make_norm(name: str, channels: int) -> nn.Module:
    if name not in NORMS:
        raise ValueError(f"norm: unknown {name!r}, expected one of {sorted(NORMS)}")
    return NORMS[name](channels)


def _downsample(in_channels: int, out_channels: int):
    """Residual projection: conv k=1 + BatchNorm when the widths differ, else identity (None)."""
    if in_channels == out_channels:
        return None
    return nn.Sequential(Conv3d(in_channels, out_channels, 1), BatchNorm(out_channels))


def _add(a: SparseTensor, b: SparseTensor) -> SparseTensor:
    """a + b; into ``a``'s features (a block's fresh norm output) when no autograd graph records
    them and the sum keeps their dtype."""
    fa, fb = a.feats, b.feats
    if no_graph(fa) and fa.shape == fb.shape and torch.promote_types(fa.dtype, fb.dtype) == fa.dtype:
        return a.replace(fa.add_(fb))
    return a.replace(fa + fb)


class MinkNeXtBlock(nn.Module):
    """conv k=first_kernel (in -> out) -> norm -> act -> conv k3 (out -> e*out) -> norm -> act ->
    conv k3 (e*out -> out) -> norm; + residual (identity or k1 + BN); act.

    Released MinkNeXt: first_kernel=1, expansion=4, norm="layer", activation="gelu".
    """

    def __init__(self, in_channels: int, out_channels: int, expansion: int = 4,
                 first_kernel: int = 1, norm: str = "layer", activation: str = "gelu"):
        super().__init__()
        hidden = expansion * out_channels
        self.conv = Conv3d(in_channels, out_channels, first_kernel)
        self.norm = make_norm(norm, out_channels)
        self.pwconv1 = Conv3d(out_channels, hidden, 3)
        self.norm1 = make_norm(norm, hidden)
        self.pwconv2 = Conv3d(hidden, out_channels, 3)
        self.norm2 = make_norm(norm, out_channels)
        self.act = make_activation(activation, inplace=True)
        self.downsample = _downsample(in_channels, out_channels)

    def forward(self, x: SparseTensor) -> SparseTensor:
        y = self.act(self.norm(self.conv(x)))
        y = self.act(self.norm1(self.pwconv1(y)))
        y = self.norm2(self.pwconv2(y))
        res = x if self.downsample is None else self.downsample(x)
        return self.act(_add(y, res))


class BasicBlock(nn.Module):
    """ResNet basic block: conv k3 -> norm -> act -> conv k3 -> norm; + residual; act."""

    def __init__(self, in_channels: int, out_channels: int, norm: str = "batch",
                 activation: str = "relu"):
        super().__init__()
        self.conv1 = Conv3d(in_channels, out_channels, 3)
        self.norm1 = make_norm(norm, out_channels)
        self.conv2 = Conv3d(out_channels, out_channels, 3)
        self.norm2 = make_norm(norm, out_channels)
        self.act = make_activation(activation, inplace=True)
        self.downsample = _downsample(in_channels, out_channels)

    def residual_branch(self, x: SparseTensor) -> SparseTensor:
        return self.norm2(self.conv2(self.act(self.norm1(self.conv1(x)))))

    def forward(self, x: SparseTensor) -> SparseTensor:
        y = self.residual_branch(x)
        res = x if self.downsample is None else self.downsample(x)
        return self.act(_add(y, res))


class BottleneckBlock(nn.Module):
    """ResNet bottleneck: conv k1 (in -> out/e) -> conv k3 -> conv k1 (-> out), norms and acts
    between; + residual; act (the paper's R1 step)."""

    def __init__(self, in_channels: int, out_channels: int, expansion: int = 4,
                 norm: str = "batch", activation: str = "relu"):
        super().__init__()
        hidden = max(1, out_channels // expansion)
        self.conv1 = Conv3d(in_channels, hidden, 1)
        self.norm1 = make_norm(norm, hidden)
        self.conv2 = Conv3d(hidden, hidden, 3)
        self.norm2 = make_norm(norm, hidden)
        self.conv3 = Conv3d(hidden, out_channels, 1)
        self.norm3 = make_norm(norm, out_channels)
        self.act = make_activation(activation, inplace=True)
        self.downsample = _downsample(in_channels, out_channels)

    def forward(self, x: SparseTensor) -> SparseTensor:
        y = self.act(self.norm1(self.conv1(x)))
        y = self.act(self.norm2(self.conv2(y)))
        y = self.norm3(self.conv3(y))
        res = x if self.downsample is None else self.downsample(x)
        return self.act(_add(y, res))


class ECALayer(nn.Module):
    """Efficient channel attention: per-item channel means -> conv1d -> sigmoid -> scale."""

    def __init__(self, channels: int, gamma: int = 2, b: int = 1):
        super().__init__()
        t = int(abs((math.log(channels, 2) + b) / gamma))
        k = t if t % 2 else t + 1
        self.conv = nn.Conv1d(1, 1, kernel_size=k, padding=(k - 1) // 2, bias=False)

    def forward(self, x: SparseTensor) -> SparseTensor:
        w = torch.sigmoid(self.conv(global_avg_pool(x).unsqueeze(1)).squeeze(1))  # [B, C]
        return x.replace(x.feats * broadcast_to_cells(x, w))


class ECABasicBlock(BasicBlock):
    """ResNet basic block with ECA on the residual branch (MinkLoc3Dv2)."""

    def __init__(self, in_channels: int, out_channels: int, norm: str = "batch",
                 activation: str = "relu"):
        super().__init__(in_channels, out_channels, norm, activation)
        self.eca = ECALayer(out_channels)

    def residual_branch(self, x: SparseTensor) -> SparseTensor:
        return self.eca(super().residual_branch(x))


BLOCKS = {"minknext": MinkNeXtBlock, "basic": BasicBlock, "bottleneck": BottleneckBlock,
          "eca": ECABasicBlock}


def make_block(kind: str, in_channels: int, out_channels: int, **options) -> nn.Module:
    """A block by kind name; ``options`` are that block's knobs."""
    if kind not in BLOCKS:
        raise ValueError(f"block: unknown kind {kind!r}, expected one of {sorted(BLOCKS)}")
    return BLOCKS[kind](in_channels, out_channels, **options)

