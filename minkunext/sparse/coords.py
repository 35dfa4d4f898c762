"""Coordinate sets and the per-forward-pass coordinate manager.

A :class:`CoordinateSet` is a fixed set of cells ``(batch, x, y, z)`` at one tensor stride, with its
int64 keys sorted once so that neighbour look-ups are a ``searchsorted``. A
:class:`CoordinateManager` owns every set derived from one input (downsampled, upsampled) and the
kernel maps between them, so that layers of one forward pass build each of them once, as
MinkowskiEngine's coordinate manager does.
"""
from __future__ import annotations

from typing import Dict, Hashable, Optional, Tuple

import torch

from ..keys import KEY_LIMIT, keys_fit, pack_keys

# Cells of any derived set stay within this many finest cells of the input's bounding box
# (a stride-s output cell lies at most s - 1 below its children; kernel offsets reach r * d * ts).
_PAD = 1 << 14
_MAX_KEY = KEY_LIMIT
_MAX_COORD = (1 << 62) - _PAD  # |coordinate| bound: padded box and keys stay inside int64


class CoordinateSet:
    """A set of unique cells at one tensor stride (rows in a fixed order)."""

    def __init__(self, manager: "CoordinateManager", coords: torch.Tensor, stride: int):
        self.manager = manager
        self.coords = coords
        self.stride = int(stride)
        self.keys = manager.keys(coords)
        self.sorted_keys, self.order = torch.sort(self.keys)
        self.id = manager._next_id()

    def __len__(self) -> int:
        return int(self.coords.shape[0])

    @property
    def device(self) -> torch.device:
        return self.coords.device

    def lookup(self, query: torch.Tensor) -> torch.Tensor:
        """Row of each query cell [M, 4] in this set, or -1 where absent."""
        keys, valid = self.manager.keys_checked(query)
        return self.lookup_keys(keys, valid)

    def lookup_keys(self, keys: torch.Tensor, valid: Optional[torch.Tensor] = None) -> torch.Tensor:
        """Row of each key in this set, or -1 where absent (or not ``valid``)."""
        n = self.sorted_keys.numel()
        if n == 0:
            return torch.full_like(keys, -1)
        pos = torch.searchsorted(self.sorted_keys, keys).clamp_(max=n - 1)
        found = self.sorted_keys[pos] == keys
        if valid is not None:
            found &= valid
        return torch.where(found, self.order[pos], torch.full_like(pos, -1))


class CoordinateManager:
    """Owns the coordinate sets and kernel maps of one forward pass."""

    def __init__(self, coords: torch.Tensor, batch_size: int):
        self.batch_size = int(batch_size)
        # bounds in Python ints: int64 arithmetic would wrap for coordinates near +-2^63
        mn, mx = (torch.stack([coords[:, 1:].min(0).values, coords[:, 1:].max(0).values]).tolist()
                  if coords.shape[0] else ([0, 0, 0], [0, 0, 0]))
        if min(mn) < -_MAX_COORD or max(mx) > _MAX_COORD:
            raise ValueError(f"coords: spatial coordinates from {min(mn)} to {max(mx)} outside "
                             f"+-{_MAX_COORD} (2^62 - 2^14) cells; use a larger cell size")
        lo = [v - _PAD for v in mn]
        span = [h + _PAD - l + 1 for h, l in zip(mx, lo)]
        self.lo = torch.tensor(lo, dtype=torch.long, device=coords.device)
        self.span = torch.tensor([min(s, _MAX_KEY) for s in span], dtype=torch.long,
                                 device=coords.device)
        sx, sy, sz = span
        self._span = (max(self.batch_size, 1), sx, sy, sz)
        if not keys_fit(self._span, _MAX_KEY):
            raise ValueError(
                "coords: spatial range too large to index (span "
                f"{sx - 2 * _PAD - 1} x {sy - 2 * _PAD - 1} x {sz - 2 * _PAD - 1} cells, "
                f"{self.batch_size} batch items); use a larger cell size")
        self.pad = _PAD
        self._ids = 0
        self.cache: Dict[Hashable, object] = {}

    def _next_id(self) -> int:
        self._ids += 1
        return self._ids

    def keys_checked(self, coords: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """int64 key of every cell and whether the cell lies inside the indexed box."""
        rel = coords[:, 1:] - self.lo
        valid = ((rel >= 0) & (rel < self.span)).all(1) & (coords[:, 0] >= 0) & (
            coords[:, 0] < max(self.batch_size, 1))
        rel = torch.where(valid[:, None], rel, torch.zeros_like(rel))
        b = torch.where(valid, coords[:, 0], torch.zeros_like(coords[:, 0]))
        return pack_keys([b, rel[:, 0], rel[:, 1], rel[:, 2]], self._span, _MAX_KEY), valid

    def key_delta(self, offsets: torch.Tensor) -> torch.Tensor:
        """Key step of spatial offsets [K, 3]: key(c + o) = key(c) + key_delta(o) inside the box."""
        sy, sz = self.span[1], self.span[2]
        return (offsets[:, 0] * sy + offsets[:, 1]) * sz + offsets[:, 2]

    def keys(self, coords: torch.Tensor) -> torch.Tensor:
        key, valid = self.keys_checked(coords)
        if not bool(valid.all()):
            raise ValueError("coords: cells outside the range this coordinate manager indexes")
        return key

    def new_set(self, coords: torch.Tensor, stride: int) -> CoordinateSet:
        return CoordinateSet(self, coords, stride)

    def release(self) -> None:
        """Drop every cached set and kernel map. Sets point back at their manager, so without
        this a finished forward pass is freed only by Python's cyclic garbage collector."""
        self.cache.clear()

    def cached(self, key: Hashable, build):
        """Return ``cache[key]``, building it once with ``build()``."""
        value = self.cache.get(key)
        if value is None:
            value = build()
            self.cache[key] = value
        return value

    def downsample(self, cset: CoordinateSet, factor: int) -> CoordinateSet:
        """Cells ``floor(c / (factor * ts)) * factor * ts`` of ``cset`` (sorted by key)."""
        out_stride = cset.stride * factor

        def build() -> CoordinateSet:
            c = cset.coords.clone()
            c[:, 1:] = torch.div(c[:, 1:], out_stride, rounding_mode="floor") * out_stride
            return self.new_set(unique_rows(self, c), out_stride)

        return self.cached(("down", cset.id, factor), build)


def unique_rows(manager: CoordinateManager, coords: torch.Tensor) -> torch.Tensor:
    """Unique cells of ``coords``, in key order."""
    keys = manager.keys(coords)
    uniq, inverse = torch.unique(keys, sorted=True, return_inverse=True)
    first = torch.full((uniq.numel(),), coords.shape[0], dtype=torch.long, device=coords.device)
    first.scatter_reduce_(0, inverse, torch.arange(coords.shape[0], device=coords.device), "amin")
    return coords[first]
