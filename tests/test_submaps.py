"""The submap builder on generated trajectories and (when present) real KITTI scans."""
from pathlib import Path

import numpy as np
import pytest

from minkunext.data.pnv import read_locations, read_submap
from minkunext.data.readers import read_points, read_pose_csv
from minkunext.data.submaps import (KITTI_CAM_TO_ZUP, KITTI_VELO_TO_CAM, SubmapOptions,
                                    build_submaps, trajectory_distance)

from test_preprocess import assert_valid_submap, street_scan

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"


def straight(n, step=1.0):
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3] = np.arange(n) * step
    return poses


def test_builder_writes_layout_and_resumes(tmp_path, rng):
    scans = [street_scan(rng, 8000) for _ in range(30)]
    srcs = [(lambda s=s: s) for s in scans]
    opts = SubmapOptions(length=10.0, spacing=5.0)
    loc = build_submaps(srcs, straight(30), tmp_path, "run1", timestamps=range(100, 130),
                        options=opts, progress=False)
    assert len(loc) == 4 and np.allclose(loc.easting, [5, 10, 15, 20], atol=1.01)
    for t in loc.timestamps:
        assert_valid_submap(read_submap(tmp_path / "run1" / "pointcloud_submaps" / f"{t}.bin"))
    assert read_locations(tmp_path / "run1" / "pointcloud_locations.csv").timestamps == loc.timestamps
    first = tmp_path / "run1" / "pointcloud_submaps" / f"{loc.timestamps[0]}.bin"
    stamp = first.stat().st_mtime_ns
    calls = []
    build_submaps([(lambda s=s: calls.append(1) or s) for s in scans], straight(30), tmp_path,
                  "run1", timestamps=range(100, 130), options=opts, progress=False)
    assert first.stat().st_mtime_ns == stamp and not calls  # resumed: nothing recomputed


def test_builder_bad_input(tmp_path, rng):
    scans = [(lambda: street_scan(rng, 8000)) for _ in range(10)]
    with pytest.raises(ValueError, match="9 poses for 10 scans"):
        build_submaps(scans, straight(9), tmp_path, "r", progress=False)
    with pytest.raises(ValueError, match="shorter than one submap"):
        build_submaps(scans, straight(10, 0.5), tmp_path, "r", progress=False)
    bad = list(scans)
    bad[4] = lambda: np.full((500, 3), np.nan)
    opts = SubmapOptions(length=6.0, spacing=3.0)
    with pytest.raises(ValueError, match="scan 4: contains NaN"):
        build_submaps(bad, straight(10), tmp_path, "r", options=opts, progress=False)
    bad[4] = lambda: np.zeros((0, 3))
    loc = build_submaps(bad, straight(10), tmp_path, "r", options=opts, skip_bad=True,
                        progress=False)
    assert len(loc) >= 1  # the empty scan was skipped, the submaps around it still built


def test_trajectory_distance():
    assert np.allclose(trajectory_distance(straight(4, 2.0)[:, :3, 3]), [0, 2, 4, 6])


@pytest.mark.skipif(not REAL.is_dir(), reason="../shared/data/real absent")
@pytest.mark.shared_data
def test_builder_on_real_kitti(tmp_path):
    frames = [0, 1, 2, 3, 4, 5]
    _, poses = read_pose_csv(REAL / "kitti00" / "poses_subset.csv")
    files = [REAL / "kitti00" / f"{i:06d}.bin" for i in frames]
    loc = build_submaps(files, poses[frames], tmp_path, "kitti00", timestamps=frames,
                        options=SubmapOptions(length=2.0, spacing=1.0), progress=False,
                        sensor_to_world=KITTI_VELO_TO_CAM, world_fix=KITTI_CAM_TO_ZUP)
    assert len(loc) >= 2 and np.all(np.diff(loc.northing) > 0.5)  # driving forward (+y)
    for t in loc.timestamps:
        assert_valid_submap(read_submap(tmp_path / "kitti00" / "pointcloud_submaps" / f"{t}.bin"))
    # the calibration convention puts consecutive scans on top of each other
    from scipy.spatial import cKDTree
    W = KITTI_CAM_TO_ZUP[None] @ poses[[0, 5]] @ KITTI_VELO_TO_CAM[None]
    a, b = (read_points(files[i])[:, :3] @ W[k, :3, :3].T + W[k, :3, 3] for k, i in ((0, 0), (1, 5)))
    d_aligned = np.median(cKDTree(a).query(b[::50])[0])
    d_raw = np.median(cKDTree(read_points(files[0])[:, :3]).query(read_points(files[5])[::50, :3])[0])
    assert d_aligned < 0.15 < d_raw


@pytest.mark.skipif(not REAL.is_dir(), reason="../shared/data/real absent")
@pytest.mark.shared_data
def test_velodyne_pair_relative_pose():
    pytest.importorskip("pypcd4")
    from scipy.spatial import cKDTree
    d = REAL / "velodyne_pair"
    a = read_points(d / "fastgicp_251370668.pcd")[:, :3]
    b = read_points(d / "fastgicp_251371071.pcd")[:, :3]
    T = np.loadtxt(d / "fastgicp_relative.txt")
    far = b[np.linalg.norm(b, axis=1) > 8]  # far points show a misalignment (near ones are dense)
    tree = cKDTree(a)
    raw = np.median(tree.query(far)[0])
    aligned = np.median(tree.query(far @ T[:3, :3].T + T[:3, 3])[0])
    assert aligned < 0.5 * raw  # measured 0.10 m vs 0.36 m: the file maps scan 2 into scan 1
