"""6-DoF refinement: a generated scene seen from two poses is registered back to their known
relative transform (large yaw included); failed registrations fall back to the next candidate;
the real Velodyne and KITTI pairs when ../shared is present."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from metric_scene import metric_scene, scan_from, yaw_pose

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
needs_real = pytest.mark.skipif(not REAL.is_dir(), reason="../shared/data/real absent")


def _pose(xyz, rpy_deg) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = Rotation.from_euler("xyz", rpy_deg, degrees=True).as_matrix()
    m[:3, 3] = xyz
    return m


@pytest.fixture(scope="module")
def pair():
    """(query scan, map scan, true transform query -> map) of one scene from two poses."""
    scene = metric_scene(seed=3, density=2.0)
    map_pose = _pose([5.0, 0.5, 1.7], [0.0, 0.0, 20.0])
    query_pose = _pose([7.5, -0.5, 1.9], [2.0, -3.0, 170.0])
    q = scan_from(scene, query_pose, max_range=35.0, seed=1)
    m = scan_from(scene, map_pose, max_range=35.0, seed=2)
    return q, m, np.linalg.inv(map_pose) @ query_pose


def test_yaw_sweep_finds_the_heading(pair):
    pytest.importorskip("small_gicp")
    from minkunext.mapping.refine import yaw_sweep
    q, m, truth = pair
    score, yaw, tx, ty = yaw_sweep(q, m)[0]
    true_yaw = np.arctan2(truth[1, 0], truth[0, 0])
    assert abs((yaw - true_yaw + np.pi) % (2 * np.pi) - np.pi) <= np.radians(10)
    assert np.hypot(tx - truth[0, 3], ty - truth[1, 3]) <= 1.5


def test_register_recovers_a_known_6dof_transform(pair):
    pytest.importorskip("small_gicp")
    from minkunext.mapping.refine import pose_errors, register
    q, m, truth = pair
    r = register(q, m)
    dt, dr = pose_errors(r.transform, truth)
    assert r.ok and r.fitness > 0.7 and r.rmse < 0.1
    assert dt < 0.05 and dr < 0.5, (dt, dr)


def test_refine_pose_falls_back_to_the_next_candidate(pair):
    pytest.importorskip("small_gicp")
    from minkunext.mapping.refine import pose_errors, refine_pose
    q, m, truth = pair
    elsewhere = scan_from(metric_scene(seed=11, density=2.0), yaw_pose(0, 0, 0, 1.7), 35.0)
    wrong_pose, right_pose = yaw_pose(100.0, 0, 0.3), yaw_pose(-20.0, 4.0, 1.0)
    r = refine_pose(q, [(elsewhere, wrong_pose), (m, right_pose)])
    assert [c for c, _ in r.tried] == [0, 1]
    assert r.tried[0][1] < 0.4 <= r.tried[1][1]
    assert r.ok and r.candidate == 1
    dt, dr = pose_errors(r.pose, right_pose @ truth)
    assert dt < 0.05 and dr < 0.5, (dt, dr)


def test_refine_pose_reports_failure_when_no_candidate_registers(pair):
    pytest.importorskip("small_gicp")
    from minkunext.mapping.refine import refine_pose
    q, _, _ = pair
    others = [scan_from(metric_scene(seed=s, density=2.0), yaw_pose(0, 0, 0, 1.7), 35.0)
              for s in (21, 22)]
    r = refine_pose(q, [(o, np.eye(4)) for o in others])
    assert not r.ok and len(r.tried) == 2 and r.fitness < 0.4


def test_bad_input_is_named(pair):
    pytest.importorskip("small_gicp")
    from minkunext.mapping.refine import RefineOptions, refine_pose, register
    q, m, _ = pair
    with pytest.raises(ValueError, match="query: 0 points"):
        register(np.zeros((0, 3)), m)
    bad = q.copy()
    bad[5, 2] = np.nan
    with pytest.raises(ValueError, match="query: contains NaN"):
        register(bad, m)
    with pytest.raises(ValueError, match="init: expected a finite 4x4"):
        register(q, m, init=np.eye(3))
    with pytest.raises(ValueError, match="candidates: no candidate"):
        refine_pose(q, [])
    with pytest.raises(ValueError, match="candidate 0: expected a finite 4x4 pose"):
        refine_pose(q, [(m, np.eye(3))])
    with pytest.raises(ValueError, match="min_fitness"):
        RefineOptions(min_fitness=1.5)


def test_missing_small_gicp_names_the_extra(monkeypatch, pair):
    from minkunext.mapping import refine
    monkeypatch.setitem(sys.modules, "small_gicp", None)
    with pytest.raises(ImportError, match=r"minkunext\[refine\]"):
        refine.register(pair[0], pair[1])


@needs_real
@pytest.mark.shared_data
def test_real_velodyne_pair_matches_its_known_transform():
    pytest.importorskip("small_gicp")
    pytest.importorskip("pypcd4")
    from minkunext.data.readers import read_points
    from minkunext.mapping.refine import pose_errors, register
    d = REAL / "velodyne_pair"
    a = read_points(d / "fastgicp_251370668.pcd")
    b = read_points(d / "fastgicp_251371071.pcd")
    truth = np.loadtxt(d / "fastgicp_relative.txt")  # maps the second scan into the first
    r = register(b, a)
    dt, dr = pose_errors(r.transform, truth)
    assert r.ok and dt <= 0.2 and dr <= 1.0, (dt, dr)  # measured 0.03 m, 0.29 deg


@needs_real
@pytest.mark.shared_data
def test_real_kitti_revisit_from_the_opposite_heading():
    pytest.importorskip("small_gicp")
    from minkunext.data.readers import read_points
    from minkunext.mapping.refine import pose_errors, register
    d = REAL / "kitti_revisit"
    a, b = read_points(d / "000720.bin"), read_points(d / "001500.bin")
    ab, ba = register(a, b), register(b, a)
    assert ab.ok and ba.ok
    yaw = np.degrees(np.arctan2(ab.transform[1, 0], ab.transform[0, 0]))
    assert 140 <= abs(yaw) <= 160  # "about 150 degrees of yaw, 2.4 m apart" (no GT pose: the
    # rows 720 and 1500 of poses_subset.csv lie 220 m apart); measured 148.6 deg, 2.48 m
    assert 2.0 <= np.linalg.norm(ab.transform[:2, 3]) <= 2.8
    dt, dr = pose_errors(ab.transform, np.linalg.inv(ba.transform))  # both ways agree
    assert dt <= 0.1 and dr <= 0.5, (dt, dr)


@needs_real
@pytest.mark.shared_data
def test_real_kitti00_pair_turned_150_degrees_matches_ground_truth():
    pytest.importorskip("small_gicp")
    from scripts import load_script
    mod = load_script("benchmarks/refine.py")
    kitti00_truth = mod.kitti00_truth  # GT poses in the Velodyne frame (sequence 00's Tr)
    from minkunext.data.readers import read_points
    from minkunext.mapping.refine import pose_errors, register, yaw_matrix
    poses = kitti00_truth(REAL, (0, 15))
    turn = yaw_matrix(np.radians(150.0))  # a revisit from the opposite heading, truth known
    query = read_points(REAL / "kitti00" / "000015.bin")[:, :3] @ turn[:3, :3].T
    r = register(query, read_points(REAL / "kitti00" / "000000.bin"))
    truth = np.linalg.inv(poses[0]) @ poses[15] @ np.linalg.inv(turn)  # 11.7 m apart
    dt, dr = pose_errors(r.transform, truth)
    assert r.ok and dt <= 0.2 and dr <= 1.0, (dt, dr)  # measured 0.06 m, 0.09 deg


def test_refine_against_map_submaps_uses_their_runs_anchors(tmp_path, pair):
    pytest.importorskip("small_gicp")
    from minkunext.data.anchors import write_anchors
    from minkunext.mapping.refine import pose_errors, refine_against_submaps
    q, m, truth = pair
    run = tmp_path / "map" / "submaps" / "run"
    elsewhere = scan_from(metric_scene(seed=11, density=2.0), yaw_pose(0, 0, 0, 1.7), 35.0)
    (run / "anchor_scans").mkdir(parents=True)
    np.save(run / "anchor_scans" / "100.npy", elsewhere.astype(np.float32))
    np.save(tmp_path / "m.npy", m)  # an anchor outside the run folder: stored absolute
    poses = np.stack([yaw_pose(50.0, 0, 0), yaw_pose(-20.0, 4.0, 1.0, 0.5)])
    write_anchors(run, ["100", "200"], [run / "anchor_scans" / "100.npy", tmp_path / "m.npy"], poses)
    doc = (run / "anchors.json").read_text()
    assert '"anchor_scans/100.npy"' in doc and str(tmp_path / "m.npy") in doc
    subs = [run / "pointcloud_20m" / "100.bin", tmp_path / "other" / "sub" / "5.bin",
            run / "pointcloud_20m" / "200.bin"]  # the second run has no anchors: skipped
    r = refine_against_submaps(q, subs)
    assert r.ok and r.candidate == 2 and [c for c, _ in r.tried] == [0, 2]
    dt, dr = pose_errors(r.pose, poses[1] @ truth)
    assert dt < 0.05 and dr < 0.5, (dt, dr)
    with pytest.raises(ValueError, match="no refinement anchors"):
        refine_against_submaps(q, [subs[1]])
    with pytest.raises(ValueError, match="no anchor for submap '300'"):
        refine_against_submaps(q, [run / "pointcloud_20m" / "300.bin"])


@needs_real
@pytest.mark.shared_data
def test_real_wrong_place_is_rejected_and_the_next_candidate_used():
    pytest.importorskip("small_gicp")
    from minkunext.data.readers import read_points
    from minkunext.mapping.refine import refine_pose
    k = REAL / "kitti00"
    query = read_points(k / "000015.bin")
    wrong = read_points(REAL / "kitti_revisit" / "000720.bin")  # another street of KITTI 00
    r = refine_pose(query, [(wrong, np.eye(4)), (read_points(k / "000000.bin"), np.eye(4))])
    # measured fitness: 0.24 against the wrong street, 0.63 against frame 0 (11.7 m away)
    assert r.tried[0][1] < 0.4 <= r.tried[1][1] and r.ok and r.candidate == 1


def test_refinement_to_dict_is_plain_json(pair):
    import json
    from minkunext.mapping.refine import Refinement
    r = Refinement(np.eye(4), np.eye(4), 0.0, float("inf"), tried=[(0, 0.0)])
    doc = json.loads(json.dumps(r.to_dict(), allow_nan=False))
    assert doc["rmse"] is None and doc["ok"] is False and doc["pose"][0] == [1.0, 0.0, 0.0, 0.0]
