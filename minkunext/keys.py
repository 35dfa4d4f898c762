"""One int64 key per integer cell: the packing shared by quantisation, coordinate sets and
preprocessing, with one overflow guard. Works on numpy arrays and torch tensors alike (imports
neither)."""
from __future__ import annotations

from typing import Any, Sequence, Tuple

KEY_LIMIT = 1 << 62  # keys stay below this (headroom for key offsets in int64)


def keys_fit(span: Sequence[int], limit: int = KEY_LIMIT) -> bool:
    """Whether cells with ``0 <= c[d] < span[d]`` pack into keys below ``limit``."""
    total = 1
    for s in span:
        s = int(s)
        if s <= 0:
            return False
        total *= s
    return total < limit


def pack_keys(columns: Sequence[Any], span: Sequence[int], limit: int = KEY_LIMIT):
    """Key ``((c0 * s1 + c1) * s2 + c2) ...`` of int64 columns with ``0 <= c[d] < span[d]``
    (row-major in ``span``); distinct cells get distinct keys. ValueError when the span's cells
    do not fit below ``limit`` (the packing would wrap)."""
    span = [int(s) for s in span]
    if len(columns) != len(span):
        raise ValueError(f"pack_keys: {len(columns)} columns for a span of {len(span)}")
    if not keys_fit(span, limit):
        raise ValueError(f"cells: a span of {' x '.join(map(str, span))} cells is too large to "
                         f"index with int64 keys (limit 2^{limit.bit_length() - 1}); use a "
                         "larger cell size")
    key = columns[0]
    for c, s in zip(columns[1:], span[1:]):
        key = key * s + c
    return key


def column_bounds(a: Any) -> Tuple[Any, Any]:
    """Per-column minima and maxima of a numpy [N, D] array (the values of ``min(0)`` /
    ``max(0)``, a column at a time: numpy's axis-0 reduction of a narrow array is ~10x slower)."""
    import numpy as np
    cols = range(a.shape[1])
    return (np.array([a[:, d].min() for d in cols], dtype=a.dtype),
            np.array([a[:, d].max() for d in cols], dtype=a.dtype))


def cell_keys(ij):
    """Integer cells [N, D] (numpy, any sign) -> int64 keys [N], equal exactly for equal rows.
    Cells are shifted to start at 0; a span too large to pack is labelled by unique rows."""
    import numpy as np
    ij = np.asarray(ij, dtype=np.int64)
    if len(ij) == 0:
        return np.zeros(0, dtype=np.int64)
    lo, hi = column_bounds(ij)
    span = [int(h) - int(l) + 1 for l, h in zip(lo, hi)]
    if keys_fit(span):
        rel = ij - lo
        return pack_keys([rel[:, d] for d in range(ij.shape[1])], span)
    _, inverse = np.unique(ij, axis=0, return_inverse=True)
    return inverse.reshape(-1).astype(np.int64)


__all__ = ["KEY_LIMIT", "keys_fit", "pack_keys", "column_bounds", "cell_keys"]
