"""Quantisation of float clouds to cells and batch collation into a SparseTensor."""
from __future__ import annotations

from typing import Sequence, Tuple, Union

import numpy as np
import torch

from ..keys import keys_fit, pack_keys
from .tensor import SparseTensor

ArrayLike = Union[np.ndarray, torch.Tensor]


def quantize(points: ArrayLike, cell_size: float) -> Tuple[torch.Tensor, torch.Tensor]:
    """Cells of a cloud: ``floor(float32(p) / float32(cell_size))`` per axis, the first point of
    each cell kept, cells in order of first occurrence (as the authors' pipeline does).

    Returns (coords int64 [M, 3], index of the kept point of each cell [M]).
    """
    p = torch.as_tensor(points)
    if p.dim() != 2 or p.shape[1] < 3:
        raise ValueError(f"points: expected shape [N, 3], got {tuple(p.shape)}")
    if not float(cell_size) > 0:
        raise ValueError(f"cell_size: expected a positive number, got {cell_size!r}")
    p = p[:, :3].to(torch.float32)
    if p.shape[0] and not bool(torch.isfinite(p).all()):
        raise ValueError("points: contain NaN or Inf")
    cells = torch.floor(p / torch.tensor(float(cell_size), dtype=torch.float32))
    if cells.shape[0] and float(cells.abs().max()) >= 2.0 ** 62:
        raise ValueError(f"points: coordinates up to {float(p.abs().max()):.3g} are beyond 2^62 "
                         f"cells of size {cell_size} (int64 cells would wrap)")
    cells = cells.to(torch.long)
    if cells.shape[0] == 0:
        return cells, torch.zeros(0, dtype=torch.long)
    lo, hi = cells.min(0).values, cells.max(0).values
    span = [int(h) - int(l) + 1 for h, l in zip(hi.tolist(), lo.tolist())]
    if keys_fit(span):
        rel = cells - lo
        uniq, inverse = torch.unique(pack_keys([rel[:, 0], rel[:, 1], rel[:, 2]], span),
                                     return_inverse=True)
    else:  # a huge extent: unique rows (slower)
        uniq, inverse = torch.unique(cells, dim=0, return_inverse=True)
    n = cells.shape[0]
    first = torch.full((uniq.shape[0],), n, dtype=torch.long, device=cells.device)
    first.scatter_reduce_(0, inverse, torch.arange(n, device=cells.device), "amin")
    first = torch.sort(first).values
    return cells[first], first


def collate(clouds: Sequence[ArrayLike], cell_size: float = 0.01,
            device: Union[str, torch.device, None] = None,
            dtype: torch.dtype = torch.float32) -> SparseTensor:
    """A batch of float clouds [N_i, 3] -> SparseTensor with one feature equal to 1 per cell."""
    parts = []
    for b, cloud in enumerate(clouds):
        try:
            cells, _ = quantize(cloud, cell_size)
        except ValueError as e:
            raise ValueError(f"clouds[{b}]: {e}") from None
        parts.append(torch.cat([torch.full((cells.shape[0], 1), b, dtype=torch.long), cells], 1))
    coords = torch.cat(parts) if parts else torch.zeros(0, 4, dtype=torch.long)
    coords = coords.to(device) if device is not None else coords
    feats = torch.ones(coords.shape[0], 1, dtype=dtype, device=coords.device)
    return SparseTensor(coords, feats, stride=1, batch_size=len(clouds))
