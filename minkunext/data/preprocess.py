"""The steps that turn metric clouds into benchmark-style submaps: ground removal, adaptive voxel
downsampling to exactly ``num_points``, centring and scaling to [-1, 1]. They are composed in one
place, :class:`minkunext.data.frame.SubmapFrame`.

Ground removal: a RANSAC plane fitted to the lowest point of every 2 m x 2 m column (normal
within ~25 degrees of vertical), refined by least squares, then a local ground height per column
(the column's lowest point where it lies within 0.5 m of the plane, else the plane). Points less
than ``ground_band`` above their column's ground are removed.
"""
from __future__ import annotations

from typing import Optional, Tuple

import numpy as np

from ..keys import cell_keys as pack_cells  # integer cells [N, D] -> int64 keys (guarded)

GROUND_CELL = 2.0


def _column_minima(xyz: np.ndarray, cell: float) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Column index of every point, and the lowest point of each column."""
    ij = np.floor(xyz[:, :2] / cell).astype(np.int64)
    _, col = np.unique(pack_cells(ij), return_inverse=True)
    col = col.reshape(-1)
    order = np.lexsort((xyz[:, 2], col))
    first = np.ones(len(order), bool)
    first[1:] = col[order][1:] != col[order][:-1]
    lowest = order[first]  # index of the lowest point of each column, by column
    return col, lowest, xyz[lowest]


def fit_ground_plane(xyz: np.ndarray, seed: int = 0, iterations: int = 200,
                     tolerance: float = 0.2, _minima=None) -> np.ndarray:
    """Plane (a, b, c, d), a x + b y + c z + d = 0 with c > 0 and unit normal, of the ground."""
    _, _, cand = _minima if _minima is not None else _column_minima(xyz, GROUND_CELL)
    if len(cand) < 3:
        raise ValueError("points: too few columns to fit a ground plane")
    rng = np.random.default_rng(seed)
    best, best_count = None, -1
    for _ in range(iterations):
        p = cand[rng.choice(len(cand), 3, replace=False)]
        n = np.cross(p[1] - p[0], p[2] - p[0])
        norm = np.linalg.norm(n)
        if norm < 1e-9:
            continue
        n /= norm
        if abs(n[2]) < 0.9:
            continue
        d = -n @ p[0]
        count = int((np.abs(cand @ n + d) < tolerance).sum())
        if count > best_count:
            best, best_count = np.append(n, d), count
    if best is None:
        raise ValueError("points: no near-horizontal ground plane found")
    inl = cand[np.abs(cand @ best[:3] + best[3]) < tolerance]
    # least squares z = a x + b y + c on the inliers
    A = np.c_[inl[:, 0], inl[:, 1], np.ones(len(inl))]
    (a, b, c), *_ = np.linalg.lstsq(A, inl[:, 2], rcond=None)
    plane = np.array([-a, -b, 1.0, -c])
    return plane / np.linalg.norm(plane[:3])


def height_above_plane(xyz: np.ndarray, plane: np.ndarray) -> np.ndarray:
    return xyz @ plane[:3] + plane[3]


def ground_mask(xyz: np.ndarray, ground_band: float = 0.25, seed: int = 0) -> np.ndarray:
    """True for points within ``ground_band`` above the local ground (or below it)."""
    minima = _column_minima(xyz, GROUND_CELL)
    plane = fit_ground_plane(xyz, seed, _minima=minima)
    h = height_above_plane(xyz, plane)
    col, lowest, _ = minima
    low_h = h[lowest]
    local = np.where(np.abs(low_h) < 0.5, low_h, 0.0)  # column ground relative to the plane
    return h - local[col] < ground_band


def voxel_downsample_exact(xyz: np.ndarray, num_points: int, seed: int = 0) -> np.ndarray:
    """Exactly ``num_points`` voxel centroids: the largest voxel size giving >= num_points
    occupied voxels (bisection), then a seeded random choice among them."""
    if len(xyz) < num_points:
        raise ValueError(f"points: {len(xyz)} points left, fewer than num_points={num_points}")
    lo_xyz = xyz.min(0)

    def voxels(size: float):
        keys = np.floor((xyz - lo_xyz) / size).astype(np.int64)
        _, inv, counts = np.unique(pack_cells(keys), return_inverse=True, return_counts=True)
        return inv.reshape(-1), counts

    # bracket the voxel size (occupied voxels fall roughly as size^-2 on surfaces), then bisect
    hi = float(np.ptp(xyz, axis=0).max()) + 1.0
    lo = hi
    while len(voxels(lo)[1]) < num_points:
        lo /= 4.0
        if lo < 1e-6:
            raise ValueError(f"points: fewer than {num_points} distinct positions")
    hi = min(hi, lo * 4.0)
    for _ in range(30):
        if hi / lo < 1.01:
            break
        mid = np.sqrt(lo * hi)
        if len(voxels(mid)[1]) >= num_points:
            lo = mid
        else:
            hi = mid
    inv, counts = voxels(lo)
    sums = np.zeros((len(counts), 3))
    np.add.at(sums, inv, xyz)
    cent = sums / counts[:, None]
    if len(cent) < num_points:  # duplicate points: fewer distinct positions than requested
        raise ValueError(f"points: only {len(cent)} distinct positions, need {num_points}")
    pick = np.random.default_rng(seed).choice(len(cent), num_points, replace=False)
    return cent[np.sort(pick)]


def normalise(points: np.ndarray, scale: Optional[float] = None) -> np.ndarray:
    """Zero mean, then divided by ``scale`` (default: the largest absolute coordinate)."""
    pts = points - points.mean(0)
    s = float(np.abs(pts).max()) if scale is None else float(scale)
    if s <= 0:
        raise ValueError("points: all at one position, cannot scale")
    pts = pts / s
    if np.abs(pts).max() > 1.0:
        raise ValueError(f"scale: {scale} m leaves points outside [-1, 1]")
    return pts


def ground_fraction(original_xyz: np.ndarray, kept_xyz: np.ndarray, band: float = 0.25,
                    seed: int = 0) -> float:
    """Fraction of ``kept_xyz`` (metric, same frame) within ``band`` of the ground plane fitted
    to ``original_xyz``: the ground left after removal."""
    plane = fit_ground_plane(original_xyz, seed)
    return float((np.abs(height_above_plane(kept_xyz, plane)) < band).mean())
