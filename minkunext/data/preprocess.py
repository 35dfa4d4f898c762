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
from ..keys import column_bounds, keys_fit, pack_keys

GROUND_CELL = 2.0


def _column_minima(xyz: np.ndarray, cell: float) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Column index of every point, and the lowest point of each column."""
    key = pack_cells(np.floor(xyz[:, :2] / cell).astype(np.int64))
    order = np.argsort(key, kind="stable")  # by column, each column's points by index
    sorted_key = key[order]
    first = np.ones(len(order), bool)
    first[1:] = sorted_key[1:] != sorted_key[:-1]
    group = np.cumsum(first) - 1  # columns numbered by key, as np.unique's inverse
    col = np.empty(len(order), np.int64)
    col[order] = group
    z = xyz[order, 2]
    at_min = np.flatnonzero(z == np.minimum.reduceat(z, np.flatnonzero(first))[group])
    g = group[at_min]
    head = np.ones(len(at_min), bool)
    head[1:] = g[1:] != g[:-1]
    lowest = order[at_min[head]]  # each column's lowest point (of equal heights the first)
    return col, lowest, xyz[lowest]


MAX_EXTENT = 1.0e6  # metres: the widest cloud ground removal takes (float64 keeps 1e-10 m)


def _centring(xyz: np.ndarray) -> np.ndarray:
    """A shift that brings ``xyz`` near the origin without moving the column grid (a multiple
    of the column size), so that far-away coordinates (UTM, ECEF) keep their geometry in
    float64; refuses clouds wider than :data:`MAX_EXTENT` naming the limit."""
    xyz = np.asarray(xyz, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] < 3 or len(xyz) == 0:
        raise ValueError(f"points: expected [N, 3] with N > 0, got shape {list(xyz.shape)}")
    if not np.isfinite(xyz[:, :3]).all():
        raise ValueError("points: NaN or Inf coordinates")
    lo, hi = column_bounds(xyz[:, :3])
    extent = float((hi - lo).max())
    if extent > MAX_EXTENT:
        raise ValueError(f"points: spread over {extent:.3g} m, more than the {MAX_EXTENT:.0e} m "
                         "ground removal takes (not metres, or not one place?)")
    return np.floor(xyz[:, :3].mean(0) / GROUND_CELL) * GROUND_CELL


def fit_ground_plane(xyz: np.ndarray, seed: int = 0, iterations: int = 200,
                     tolerance: float = 0.2, _minima=None) -> np.ndarray:
    """Plane (a, b, c, d), a x + b y + c z + d = 0 with c > 0 and unit normal, of the ground.
    Fitted near the origin (see :func:`_centring`) and returned in the cloud's coordinates."""
    if _minima is None:
        shift = _centring(xyz)
        plane = fit_ground_plane(np.asarray(xyz, np.float64)[:, :3] - shift, seed, iterations,
                                 tolerance, _column_minima(np.asarray(xyz, np.float64)[:, :3]
                                                           - shift, GROUND_CELL))
        return np.append(plane[:3], plane[3] - plane[:3] @ shift)
    _, _, cand = _minima
    if len(cand) < 3:
        raise ValueError("points: too few columns to fit a ground plane")
    rng = np.random.default_rng(seed)
    best, best_count = None, -1
    for _ in range(iterations):
        p = cand[rng.choice(len(cand), 3, replace=False)]
        (u0, u1, u2), (v0, v1, v2) = (p[1] - p[0]).tolist(), (p[2] - p[0]).tolist()
        n = np.array([u1 * v2 - u2 * v1, u2 * v0 - u0 * v2, u0 * v1 - u1 * v0])  # np.cross's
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
    """True for points within ``ground_band`` above the local ground (or below it); the same
    mask for a cloud moved far away (by whole columns)."""
    xyz = np.asarray(xyz, dtype=np.float64)[:, :3] - _centring(xyz)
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
    lo_xyz, hi_xyz = column_bounds(xyz)

    def keys(size: float) -> np.ndarray:
        cells = np.floor((xyz - lo_xyz) / size).astype(np.int64)  # >= 0: row-major keys
        # the largest cell of each axis is the extreme point's (the same operations): keys
        # over this span sort as pack_cells' do (its shift is 0 here)
        span = (np.floor((hi_xyz - lo_xyz) / size).astype(np.int64) + 1).tolist()
        if not keys_fit(span):
            return pack_cells(cells)
        return pack_keys([cells[:, d] for d in range(cells.shape[1])], span)

    def voxels(size: float):
        _, inv, counts = np.unique(keys(size), return_inverse=True, return_counts=True)
        return inv.reshape(-1), counts

    def occupied(size: float) -> int:
        k = np.sort(keys(size))
        return int(np.count_nonzero(k[1:] != k[:-1])) + 1

    # bracket the voxel size (occupied voxels fall roughly as size^-2 on surfaces), then bisect
    hi = float((hi_xyz - lo_xyz).max()) + 1.0
    lo = hi
    while occupied(lo) < num_points:
        lo /= 4.0
        if lo < 1e-6:
            raise ValueError(f"points: fewer than {num_points} distinct positions")
    hi = min(hi, lo * 4.0)
    for _ in range(30):
        if hi / lo < 1.01:
            break
        mid = np.sqrt(lo * hi)
        if occupied(mid) >= num_points:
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


NORMALISED_LIMIT = 2.0  # |coordinate| of a normalised submap: [-1, 1], rotated up to sqrt(2)


def check_clouds(clouds, quantization_size: float = 0.01) -> None:
    """ValueError naming ``clouds[i]`` unless every cloud is a finite float array [N, 3] with
    N > 0 points, not all in one cell of ``quantization_size``, in the normalised frame (no
    coordinate beyond :data:`NORMALISED_LIMIT` cells-equivalent: 200 cells of the size given)."""
    if isinstance(clouds, (str, bytes)) or not hasattr(clouds, "__len__"):
        raise ValueError(f"clouds: expected a list of point arrays [N, 3], got "
                         f"{type(clouds).__name__}")
    if isinstance(clouds, np.ndarray) and clouds.ndim == 2:
        raise ValueError(f"clouds: got one array {list(clouds.shape)}; pass a list of clouds "
                         "([cloud] for one)")
    q = float(quantization_size)
    if not (np.isfinite(q) and q > 0):
        raise ValueError(f"quantization_size: expected a finite number > 0, got "
                         f"{quantization_size!r}")
    limit = NORMALISED_LIMIT * q / 0.01
    for i, c in enumerate(clouds):
        if isinstance(c, (str, bytes)) or c is None:
            raise ValueError(f"clouds[{i}]: expected an array of points [N, 3], got "
                             f"{type(c).__name__}")
        try:
            a = np.asarray(c)
        except (ValueError, TypeError) as e:
            raise ValueError(f"clouds[{i}]: not an array of points ({e})") from None
        if a.dtype.kind not in "fiu":
            raise ValueError(f"clouds[{i}]: expected numbers, got an array of dtype {a.dtype}")
        if a.ndim != 2 or a.shape[1] != 3:
            raise ValueError(f"clouds[{i}]: expected points [N, 3], got shape {list(a.shape)}")
        if a.shape[0] == 0:
            raise ValueError(f"clouds[{i}]: has no points; a descriptor of nothing is undefined")
        if not np.isfinite(a).all():
            raise ValueError(f"clouds[{i}]: {int((~np.isfinite(a).all(1)).sum())} points with NaN "
                             "or Inf")
        lo, hi = column_bounds(a)
        extent = float((hi - lo).max())
        if extent < q:
            raise ValueError(f"clouds[{i}]: all {len(a)} points lie in one cell of "
                             f"{q:g} (at {np.round(a[0].astype(float), 4).tolist()}): a degenerate "
                             "cloud, no shape to describe")
        m = float(np.abs(a).max())
        if m > limit:
            raise ValueError(f"clouds[{i}]: coordinates up to {m:.4g}, not a normalised submap "
                             f"(expected within [-1, 1] for cells of {q:g}); metric points "
                             "become submaps through SubmapFrame(...).apply (embed --raw)")
