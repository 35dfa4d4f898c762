"""Kernel offsets in MinkowskiEngine's layout and kernel maps (input row, output row) per offset.

Layout (as MinkowskiEngine 0.5.4 stores kernels, so the authors' checkpoints load unchanged):

* a kernel is ``(k**3, Cin, Cout)``; each output row is ``input_row @ W[i]``;
* kernel index ``i`` -> offset, x varying fastest: ``a = i % k``, ``b = (i // k) % k``,
  ``c = i // k**2``, offset ``(a - r, b - r, c - r) * dilation * unit`` with ``r = (k - 1) // 2``
  for odd ``k`` and ``r = 0`` for even ``k`` (for k=3 index 13 is the centre; for k=2
  ``i = dx + 2 dy + 4 dz``);
* a convolution is a cross-correlation: ``out[o] = sum_i in[o + offset_i] @ W[i]`` with ``unit`` the
  tensor stride of the input;
* a transposed convolution scatters: ``out[p + offset_i] += in[p] @ W[i]`` with ``unit`` the tensor
  stride of the output.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import List

import torch

from .coords import CoordinateSet

_QUERY_ROWS = 1 << 21


def kernel_offsets(kernel_size: int, device=None) -> torch.Tensor:
    """Offsets [k**3, 3] (in units of one step) in MinkowskiEngine's kernel order."""
    k = int(kernel_size)
    r = (k - 1) // 2 if k % 2 == 1 else 0
    i = torch.arange(k ** 3, device=device)
    return torch.stack([i % k, (i // k) % k, i // (k * k)], 1) - r


@dataclass
class KernelMap:
    """Pairs (in row, out row) grouped by kernel offset, in offset order."""

    in_idx: torch.Tensor
    out_idx: torch.Tensor
    counts: List[int]
    identity: List[bool]  # offset whose pairs are exactly row i -> row i for every row
    num_in: int
    num_out: int

    @property
    def num_pairs(self) -> int:
        return int(self.in_idx.numel())

    def groups(self):
        """Yield (kernel index, in rows, out rows, is identity) for every non-empty offset."""
        start = 0
        for i, n in enumerate(self.counts):
            if n:
                yield i, self.in_idx[start:start + n], self.out_idx[start:start + n], self.identity[i]
            start += n


def build_kernel_map(in_set: CoordinateSet, out_set: CoordinateSet, kernel_size: int,
                     dilation: int, transposed: bool) -> KernelMap:
    """Kernel map between two coordinate sets (see the module docstring for the rules)."""
    device = out_set.coords.device
    kv = int(kernel_size) ** 3
    n_out = len(out_set)
    unit = out_set.stride if transposed else in_set.stride
    offs = kernel_offsets(kernel_size, device) * (dilation * unit)
    if transposed:
        offs = -offs  # out[f] gets in[f - offset]
    if n_out == 0 or len(in_set) == 0:
        empty = torch.zeros(0, dtype=torch.long, device=device)
        return KernelMap(empty, empty, [0] * kv, [False] * kv, len(in_set), n_out)
    out_rows = torch.arange(n_out, device=device)
    in_parts, out_parts, count_parts = [], [], []
    step = max(1, _QUERY_ROWS // n_out)  # bound the transient query buffer
    for s in range(0, kv, step):
        o = offs[s:s + step]
        query = out_set.coords.unsqueeze(0).repeat(o.shape[0], 1, 1)
        query[:, :, 1:] += o[:, None, :]
        found = in_set.lookup(query.reshape(-1, 4)).view(o.shape[0], n_out)
        mask = found >= 0
        in_parts.append(found[mask])
        out_parts.append(out_rows.expand(o.shape[0], n_out)[mask])
        count_parts.append(mask.sum(1))
    in_idx = torch.cat(in_parts)
    out_idx = torch.cat(out_parts)
    counts = torch.cat(count_parts).tolist()
    same = in_set is out_set
    identity = [False] * kv
    if same:
        centre = (offs == 0).all(1).nonzero().flatten().tolist()
        for i in centre:
            identity[i] = counts[i] == n_out  # a cell always finds itself
    return KernelMap(in_idx, out_idx, counts, identity, len(in_set), n_out)
