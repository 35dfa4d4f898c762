"""Ground removal, downsampling and the submap frame, on generated fixtures and (when present)
real scans."""
from pathlib import Path

import numpy as np
import pytest

from minkunext.data.frame import SubmapFrame
from minkunext.data.preprocess import (fit_ground_plane, ground_fraction, ground_mask,
                                       voxel_downsample_exact)
from minkunext.data.readers import read_points, read_pose_csv

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
needs_real = pytest.mark.skipif(not REAL.is_dir(), reason="../shared/data/real absent")


def street_scan(rng, n=40000, tilt=0.02):
    """A metric street scene: a tilted ground plane, two facades, poles, a tree crown."""
    g = rng.uniform(-30, 30, (n // 2, 2))
    ground = np.c_[g, tilt * g[:, 0] - 1.7 + rng.normal(0, 0.03, len(g))]
    walls = []
    for y in (-8.0, 9.0):
        w = np.c_[rng.uniform(-30, 30, n // 6), np.full(n // 6, y), rng.uniform(-1.5, 10, n // 6)]
        w[:, 2] += tilt * w[:, 0]
        walls.append(w)
    crown = rng.normal([5, 4, 4], [1.5, 1.5, 1.0], (n // 6, 3))
    return np.concatenate([ground, *walls, crown])


def assert_valid_submap(s, n=4096):
    assert s.shape == (n, 3) and s.dtype == np.float64
    assert np.isfinite(s).all() and np.abs(s).max() <= 1.0 + 1e-12
    assert np.abs(s.mean(0)).max() < 1e-9
    assert len(np.unique(s, axis=0)) == n


def test_ground_plane_and_removal(rng):
    pts = street_scan(rng)
    plane = fit_ground_plane(pts)
    assert abs(plane[0] / plane[2] + 0.02) < 0.005  # recovers the tilt
    g = ground_mask(pts)
    true_ground = np.arange(len(pts)) < 20000
    assert g[true_ground].mean() > 0.98 and g[~true_ground].mean() < 0.1
    assert ground_fraction(pts, pts[~g]) < 0.02


def test_frame_submap_valid_and_deterministic(rng):
    pts = street_scan(rng)
    a, b = SubmapFrame().apply(pts), SubmapFrame().apply(pts.copy())
    assert_valid_submap(a)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, SubmapFrame(seed=1).apply(pts))  # the seed is used
    kept = SubmapFrame(num_points=1000, remove_ground=False, crop=None, scale="max").apply(pts)
    assert_valid_submap(kept, 1000)
    # ground removal on: (almost) no ground left in the submap; off: the ground stays
    ground = SubmapFrame(crop=None, scale="max", num_points=1000).apply(pts)
    def low(s):  # fraction of points on the lowest plane of the scene's tilt (about 0.15 m)
        r = s[:, 2] - 0.02 * s[:, 0]
        return float((r < r.min() + 0.005).mean())
    assert low(kept) > 0.5 and low(ground) < 0.1  # measured 0.63 and 0.02


def test_voxel_downsample_exact_count_and_centroids(rng):
    pts = rng.uniform(0, 10, (5000, 3))
    sub = voxel_downsample_exact(pts, 700)
    assert sub.shape == (700, 3) and len(np.unique(sub, axis=0)) == 700
    assert sub.min() >= 0 and sub.max() <= 10  # centroids of points inside the box
    with pytest.raises(ValueError, match="only 1 distinct|fewer than 10 distinct"):
        voxel_downsample_exact(np.ones((50, 3)), 10)


@needs_real
@pytest.mark.shared_data
def test_real_scans_to_valid_submaps():
    files = [REAL / "kitti00" / "000000.bin", REAL / "kitti_revisit" / "000720.bin",
             REAL / "single_scans" / "nuscenes_lidar_top.pcd.bin",
             REAL / "single_scans" / "kitti_000008_fov.bin"]
    try:
        import pypcd4  # noqa: F401
        files.append(REAL / "velodyne_pair" / "fastgicp_251370668.pcd")
    except ImportError:  # the other formats are still checked
        pass
    for f in files:
        pts = read_points(f)[:, :3]
        g = ground_mask(pts)
        assert 0.1 < g.mean() < 0.8, f
        assert ground_fraction(pts, pts[~g]) < 0.06, f  # measured 0.1-4.9 % on these scans
        assert_valid_submap(SubmapFrame().apply(pts))
    t, poses = read_pose_csv(REAL / "kitti00" / "poses_subset.csv")
    assert poses.shape == (2239, 4, 4) and np.allclose(poses[0, :3, :3], np.eye(3), atol=1e-6)


def test_column_minima_equal_a_loop_over_columns(rng):
    from minkunext.data.preprocess import _column_minima
    xyz = np.c_[rng.uniform(-9, 9, (3000, 2)), np.round(rng.uniform(0, 2, 3000), 1)]  # ties
    xyz[:40] = xyz[40:80]  # duplicate points: the first index of equal lowest heights wins
    col, lowest, low_xyz = _column_minima(xyz, 2.0)
    cells = [tuple(c) for c in np.floor(xyz[:, :2] / 2.0).astype(int)]
    names = sorted(set(cells))  # columns numbered in key order: (i, j) lexicographic
    want_col = np.array([names.index(c) for c in cells])
    want_low = []
    for c in names:
        idx = [i for i, cc in enumerate(cells) if cc == c]
        want_low.append(min(idx, key=lambda i: (xyz[i, 2], i)))
    assert np.array_equal(col, want_col)
    assert np.array_equal(lowest, want_low)
    assert np.array_equal(low_xyz, xyz[want_low])


def test_voxel_downsample_equals_a_row_unique_reference(rng):
    """The bisection's voxel size and the chosen centroids, against np.unique over rows."""
    pts = np.c_[rng.uniform(-20, 20, (6000, 2)), rng.uniform(0, 3, 6000)]

    def centroids(size):
        cells = np.floor((pts - pts.min(0)) / size).astype(np.int64)
        _, inv, counts = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
        sums = np.zeros((len(counts), 3))
        np.add.at(sums, inv.reshape(-1), pts)
        return sums / counts[:, None]
    lo = hi = float(np.ptp(pts, axis=0).max()) + 1.0
    while len(centroids(lo)) < 900:
        lo /= 4.0
    hi = min(hi, lo * 4.0)
    for _ in range(30):
        if hi / lo < 1.01:
            break
        mid = np.sqrt(lo * hi)
        lo, hi = (mid, hi) if len(centroids(mid)) >= 900 else (lo, mid)
    cent = centroids(lo)
    pick = np.sort(np.random.default_rng(0).choice(len(cent), 900, replace=False))
    assert np.array_equal(voxel_downsample_exact(pts, 900), cent[pick])


def test_column_bounds_equal_numpy_reductions(rng):
    from minkunext.keys import column_bounds
    for a in (rng.normal(0, 5, (777, 3)), rng.integers(-50, 50, (100, 2))):
        lo, hi = column_bounds(a)
        assert np.array_equal(lo, a.min(0)) and np.array_equal(hi, a.max(0))
        assert lo.dtype == a.dtype
