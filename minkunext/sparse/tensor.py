"""The sparse tensor: cells (batch, x, y, z) at one tensor stride with a feature row each."""
from __future__ import annotations

from typing import Optional

import torch

from .coords import CoordinateManager, CoordinateSet


class SparseTensor:
    """Features on a set of occupied cells.

    ``coords`` is int [N, 4] = (batch index, x, y, z) in units of the finest cell; at tensor stride
    ``s`` every spatial coordinate is a multiple of ``s``. ``feats`` is float [N, C]. Tensors derived
    from one another by the layers of this package share one :class:`CoordinateManager`, which
    builds every coordinate set and kernel map once.
    """

    def __init__(self, coords: torch.Tensor, feats: torch.Tensor, stride: int = 1,
                 batch_size: Optional[int] = None):
        coords, feats, stride = _validate(coords, feats, stride)
        if batch_size is None:
            batch_size = int(coords[:, 0].max()) + 1 if coords.shape[0] else 0
        elif coords.shape[0] and int(coords[:, 0].max()) >= batch_size:
            raise ValueError(f"coords: batch index {int(coords[:, 0].max())} >= batch_size "
                             f"{batch_size}")
        manager = CoordinateManager(coords, batch_size)
        cset = manager.new_set(coords, stride)
        if torch.unique(cset.keys).numel() != coords.shape[0]:
            raise ValueError("coords: duplicate cells (each cell may appear once)")
        self._init(cset, feats)

    def _init(self, cset: CoordinateSet, feats: torch.Tensor) -> None:
        self.cset = cset
        self.feats = feats

    @classmethod
    def from_set(cls, cset: CoordinateSet, feats: torch.Tensor) -> "SparseTensor":
        """A tensor on an existing coordinate set (no validation, shares the manager)."""
        obj = cls.__new__(cls)
        obj._init(cset, feats)
        return obj

    @property
    def coords(self) -> torch.Tensor:
        return self.cset.coords

    @property
    def stride(self) -> int:
        return self.cset.stride

    @property
    def manager(self) -> CoordinateManager:
        return self.cset.manager

    @property
    def batch_size(self) -> int:
        return self.cset.manager.batch_size

    @property
    def num_channels(self) -> int:
        return int(self.feats.shape[1])

    def __len__(self) -> int:
        return int(self.feats.shape[0])

    def replace(self, feats: torch.Tensor) -> "SparseTensor":
        """Same cells, new features."""
        if feats.dim() != 2 or feats.shape[0] != self.feats.shape[0]:
            raise ValueError(f"feats: expected [{self.feats.shape[0]}, C], got {tuple(feats.shape)}")
        return SparseTensor.from_set(self.cset, feats)

    def decomposed_features(self):
        """List over batch items of their feature rows."""
        b = self.coords[:, 0]
        return [self.feats[b == i] for i in range(self.batch_size)]

    def __repr__(self) -> str:
        return (f"SparseTensor(cells={len(self)}, channels={self.num_channels}, stride={self.stride}, "
                f"batch_size={self.batch_size}, device={self.feats.device})")


def _validate(coords, feats, stride):
    if not isinstance(coords, torch.Tensor):
        coords = torch.as_tensor(coords)
    if not isinstance(feats, torch.Tensor):
        feats = torch.as_tensor(feats)
    if coords.dtype.is_floating_point or coords.dtype == torch.bool or coords.is_complex():
        raise ValueError(f"coords: expected an integer tensor, got dtype {coords.dtype}")
    if coords.dim() != 2 or coords.shape[1] != 4:
        raise ValueError(f"coords: expected shape [N, 4] (batch, x, y, z), got {tuple(coords.shape)}")
    coords = coords.to(torch.long)
    if feats.dim() != 2:
        raise ValueError(f"feats: expected shape [N, C], got {tuple(feats.shape)}")
    if not feats.dtype.is_floating_point:
        raise ValueError(f"feats: expected a floating-point tensor, got dtype {feats.dtype}")
    if feats.shape[0] != coords.shape[0]:
        raise ValueError(f"feats: {feats.shape[0]} rows but coords has {coords.shape[0]}")
    if isinstance(stride, bool) or int(stride) != stride or int(stride) < 1:
        raise ValueError(f"stride: expected a positive integer, got {stride!r}")
    stride = int(stride)
    if coords.shape[0]:
        if int(coords[:, 0].min()) < 0:
            raise ValueError("coords: negative batch index")
        if stride > 1 and bool((torch.remainder(coords[:, 1:], stride) != 0).any()):
            raise ValueError(f"coords: spatial coordinates must be multiples of the stride {stride}")
    coords = coords.to(feats.device)
    return coords, feats, stride
