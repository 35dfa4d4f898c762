"""Sparse 3D convolution and transposed convolution modules (MinkowskiEngine layout)."""
from __future__ import annotations

import math
from typing import Optional, Union

import torch
from torch import nn

from .coords import CoordinateSet, unique_rows
from .functional import autocast_dtype, sparse_conv
from .kernel_map import build_kernel_map, kernel_offsets
from .tensor import SparseTensor


def _positive_int(name: str, value) -> int:
    if isinstance(value, bool) or int(value) != value or int(value) < 1:
        raise ValueError(f"{name}: expected a positive integer, got {value!r}")
    return int(value)


class _ConvBase(nn.Module):
    transposed = False

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, stride: int = 1,
                 dilation: int = 1, bias: bool = False):
        super().__init__()
        self.in_channels = _positive_int("in_channels", in_channels)
        self.out_channels = _positive_int("out_channels", out_channels)
        self.kernel_size = _positive_int("kernel_size", kernel_size)
        self.stride = _positive_int("stride", stride)
        self.dilation = _positive_int("dilation", dilation)
        self.kernel_volume = self.kernel_size ** 3
        self.weight = nn.Parameter(torch.empty(self.kernel_volume, self.in_channels, self.out_channels))
        self.bias = nn.Parameter(torch.zeros(1, self.out_channels)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """MinkowskiEngine's default: kernel and bias uniform(-s, s), s = 1 / sqrt(C * k^3) with
        C = Cin (Cout for a transposed convolution)."""
        n = (self.out_channels if self.transposed else self.in_channels) * self.kernel_volume
        bound = 1.0 / math.sqrt(n)
        with torch.no_grad():
            self.weight.uniform_(-bound, bound)
            if self.bias is not None:
                self.bias.uniform_(-bound, bound)

    def kaiming_init_(self) -> None:
        """``ME.utils.kaiming_normal_(kernel, mode="fan_out", nonlinearity="relu")`` as the released
        networks apply it: std sqrt(2 / fan_out), fan_out = k^3 * Cout for a [k^3, Cin, Cout]
        kernel, but Cin for a k=1 kernel (MinkowskiEngine stores it 2-D as [Cin, Cout])."""
        fan_out = self.in_channels if self.kernel_volume == 1 else self.kernel_volume * self.out_channels
        with torch.no_grad():
            self.weight.normal_(0.0, math.sqrt(2.0 / fan_out))

    def _check_input(self, x: SparseTensor) -> None:
        if not isinstance(x, SparseTensor):
            raise ValueError(f"input: expected a SparseTensor, got {type(x).__name__}")
        if x.num_channels != self.in_channels:
            raise ValueError(f"input: {type(self).__name__} expects {self.in_channels} channels, "
                             f"got {x.num_channels}")

    def _convolve(self, x: SparseTensor, out_set: CoordinateSet) -> SparseTensor:
        key = ("kmap", x.cset.id, out_set.id, self.kernel_size, self.dilation, self.transposed)
        kmap = x.manager.cached(key, lambda: build_kernel_map(
            x.cset, out_set, self.kernel_size, self.dilation, self.transposed))
        weight = self.weight
        if weight.dtype != x.feats.dtype and autocast_dtype(x.feats, weight) is None:
            raise ValueError(f"input: features are {x.feats.dtype} but the weight is {weight.dtype}")
        out = sparse_conv(x.feats, weight, kmap, self.bias)  # in the autocast dtype under autocast
        return SparseTensor.from_set(out_set, out)

    def extra_repr(self) -> str:
        return (f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, "
                f"stride={self.stride}, dilation={self.dilation}, bias={self.bias is not None}")


class Conv3d(_ConvBase):
    """Sparse convolution. Stride 1 keeps the input cells (submanifold); stride s > 1 maps every
    cell c to ``floor(c / (s * ts)) * s * ts`` and convolves onto those cells."""

    def forward(self, x: SparseTensor) -> SparseTensor:
        self._check_input(x)
        out_set = x.cset if self.stride == 1 else x.manager.downsample(x.cset, self.stride)
        return self._convolve(x, out_set)


class ConvTranspose3d(_ConvBase):
    """Sparse transposed convolution from tensor stride ts to ts / stride.

    ``forward(x, target)`` produces exactly the cells of ``target`` (a SparseTensor or coordinate
    set at the finer stride, e.g. the encoder's for a U-Net skip), row for row; with no target it
    produces every cell ``p + offset_i * ts_out`` of each input cell p (for k=2, s=2: the 8 children).
    """

    transposed = True

    def forward(self, x: SparseTensor,
                target: Optional[Union[SparseTensor, CoordinateSet]] = None) -> SparseTensor:
        self._check_input(x)
        if x.stride % self.stride:
            raise ValueError(f"input: tensor stride {x.stride} is not divisible by the transposed "
                             f"stride {self.stride}")
        out_stride = x.stride // self.stride
        if target is None:
            out_set = x.manager.cached(("up", x.cset.id, self.kernel_size, self.dilation, self.stride),
                                       lambda: self._generate(x, out_stride))
        else:
            out_set = target.cset if isinstance(target, SparseTensor) else target
            if out_set.manager is not x.manager:
                raise ValueError("target: comes from another forward pass (coordinate manager)")
            if out_set.stride != out_stride:
                raise ValueError(f"target: tensor stride {out_set.stride}, expected {out_stride}")
        return self._convolve(x, out_set)

    def _generate(self, x: SparseTensor, out_stride: int) -> CoordinateSet:
        offs = kernel_offsets(self.kernel_size, x.coords.device) * (self.dilation * out_stride)
        c = x.coords.unsqueeze(0).repeat(offs.shape[0], 1, 1)
        c[:, :, 1:] += offs[:, None, :]
        return x.manager.new_set(unique_rows(x.manager, c.reshape(-1, 4)), out_stride)
