"""Neighbour tables of a kernel map for the output-stationary kernels (cpp, triton).

``out_t[o, k]`` is the input row that output row ``o`` reads through offset ``k`` (-1: none);
``in_t[i, k]`` the output row that input row ``i`` feeds through offset ``k``: the table of the
transposed map, which gives the input gradient. Built once per map, on the map's device."""
from __future__ import annotations

from typing import NamedTuple

import torch

from ..kernel_map import KernelMap


class NeighbourTables(NamedTuple):
    out_t: torch.Tensor  # [num_out, K] int32
    in_t: torch.Tensor  # [num_in, K] int32
    identity: torch.Tensor  # [K] bool (CPU): offset k maps row i to row i for every row
    bounds: torch.Tensor  # [K + 1] int64 (CPU): offset k's pairs are in_idx[bounds[k]:bounds[k+1]]


def neighbour_tables(kmap: KernelMap) -> NeighbourTables:
    """The tables of ``kmap`` (built on first use and kept with the map)."""
    def build() -> NeighbourTables:
        k = len(kmap.counts)
        pos, rows, _ = kmap.dense_pairs(0)
        device = rows.device
        out_t = torch.full((kmap.num_out * k,), -1, dtype=torch.int32, device=device)
        out_t[pos] = rows.to(torch.int32)
        kidx, orow = pos % k, pos // k
        in_t = torch.full((kmap.num_in * k,), -1, dtype=torch.int32, device=device)
        in_t[rows * k + kidx] = orow.to(torch.int32)
        ident = torch.tensor(kmap.identity, dtype=torch.bool)
        bounds = torch.zeros(k + 1, dtype=torch.int64)
        bounds[1:] = torch.cumsum(torch.tensor(kmap.counts, dtype=torch.int64), 0)
        return NeighbourTables(out_t.view(kmap.num_out, k), in_t.view(kmap.num_in, k), ident,
                               bounds)
    return kmap.derived("neighbour-tables", build)
