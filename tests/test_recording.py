"""ROS1 / ROS2 (MCAP, sqlite3) recordings written with rosbags' writer from generated scans, read
back by field name; poses from a pose topic or from KISS-ICP odometry; submaps from a recording."""
from __future__ import annotations

import sys

import numpy as np
import pytest

from minkunext.data.pnv.areas import LOCATIONS_CSV, SUBMAP_DIR
from metric_scene import metric_scene, scan_from, yaw_pose


def _types(ros1: bool):
    pytest.importorskip("rosbags")
    from rosbags.typesys import Stores, get_typestore
    return get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)


def _header(ts, t: float, frame: str = "lidar"):
    T = ts.types
    kw = {"seq": 0} if "seq" in T["std_msgs/msg/Header"].__dataclass_fields__ else {}
    sec = int(t)
    return T["std_msgs/msg/Header"](
        **kw, stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=int(round((t - sec) * 1e9))),
        frame_id=frame)


# layouts: name -> (fields [(name, offset, datatype)], point_step, big endian)
PADDED = ([("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 16, 7), ("ring", 20, 4)], 32, False)
SHUFFLED_BE = ([("intensity", 0, 2), ("z", 1, 8), ("x", 9, 8), ("y", 17, 8)], 28, True)
NO_Z = ([("x", 0, 7), ("y", 4, 7), ("intensity", 8, 7)], 16, False)


def _cloud(ts, t: float, pts: np.ndarray, layout, height: int = 1, row_pad: int = 0):
    """A PointCloud2 of ``pts`` [N, 4] packed into ``layout`` with ``height`` rows, each row
    followed by ``row_pad`` garbage bytes; padding bytes are filled with 0xAB."""
    T = ts.types
    fields, step, big = layout
    kinds = {2: "u1", 4: "u2", 7: "f4", 8: "f8"}
    order = ">" if big else "<"
    dt = np.dtype({"names": [f[0] for f in fields], "formats": [order + kinds[f[2]] for f in fields],
                   "offsets": [f[1] for f in fields], "itemsize": step})
    n = len(pts)
    assert n % height == 0
    width = n // height
    buf = np.full(n * step, 0xAB, np.uint8)
    rec = buf.view(dt)
    cols = {"x": 0, "y": 1, "z": 2, "intensity": 3}
    for name, _, _ in fields:
        rec[name] = pts[:, cols[name]] if name in cols else 7
    rows = buf.reshape(height, width * step)
    rows = np.concatenate([rows, np.full((height, row_pad), 0xCD, np.uint8)], axis=1)
    PF = T["sensor_msgs/msg/PointField"]
    return T["sensor_msgs/msg/PointCloud2"](
        header=_header(ts, t), height=height, width=width,
        fields=[PF(name=f[0], offset=f[1], datatype=f[2], count=1) for f in fields],
        is_bigendian=big, point_step=step, row_step=width * step + row_pad,
        data=rows.ravel().copy(), is_dense=True)


def _pose_msg(ts, t: float, m: np.ndarray, odometry: bool):
    from scipy.spatial.transform import Rotation
    T = ts.types
    q = Rotation.from_matrix(m[:3, :3]).as_quat()
    pose = T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=m[0, 3], y=m[1, 3], z=m[2, 3]),
        orientation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))
    if not odometry:
        return "geometry_msgs/msg/PoseStamped", T["geometry_msgs/msg/PoseStamped"](
            header=_header(ts, t, "map"), pose=pose)
    cov = np.zeros(36)
    twist = T["geometry_msgs/msg/Twist"](linear=T["geometry_msgs/msg/Vector3"](x=0, y=0, z=0),
                                         angular=T["geometry_msgs/msg/Vector3"](x=0, y=0, z=0))
    return "nav_msgs/msg/Odometry", T["nav_msgs/msg/Odometry"](
        header=_header(ts, t, "map"), child_frame_id="base",
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=cov))


def write_bag(path, kind: str, clouds, poses=None, topic="/points", pose_topic="/pose",
              odometry=False):
    """A recording at ``path`` (kind 'ros1', 'mcap' or 'sqlite3'): ``clouds`` is a list of
    (t, PointCloud2 message), ``poses`` a list of (t, 4x4)."""
    ts = _types(kind == "ros1")
    if kind == "ros1":
        from rosbags.rosbag1 import Writer
        writer, ser = Writer(path), ts.serialize_ros1
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer
        plugin = StoragePlugin.MCAP if kind == "mcap" else StoragePlugin.SQLITE3
        writer, ser = Writer(path, version=9, storage_plugin=plugin), ts.serialize_cdr
    pc2 = "sensor_msgs/msg/PointCloud2"
    with writer:
        conn = writer.add_connection(topic, pc2, typestore=ts)
        pconn = None
        for t, m in poses or []:
            typ, msg = _pose_msg(ts, t, m, odometry)
            if pconn is None:
                pconn = writer.add_connection(pose_topic, typ, typestore=ts)
            writer.write(pconn, int(t * 1e9), ser(msg, typ))
        for t, msg in clouds:
            writer.write(conn, int(t * 1e9), ser(msg, pc2))
    return path


def _points(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.c_[rng.uniform(-50, 50, (n, 3)), rng.integers(0, 256, n)].astype(np.float32)


def test_ros1_padded_layout_round_trip(tmp_path):
    from minkunext.data.recording import read_recording, recording_topics
    ts = _types(True)
    pts = [_points(300, s) for s in range(3)]
    bag = write_bag(tmp_path / "a.bag", "ros1",
                    [(10.0 + 0.1 * i, _cloud(ts, 10.0 + 0.1 * i, p, PADDED)) for i, p in enumerate(pts)])
    assert recording_topics(bag) == {"/points": "sensor_msgs/msg/PointCloud2"}
    rec = read_recording(bag, "/points")
    assert rec.poses is None
    np.testing.assert_allclose(rec.timestamps, [10.0, 10.1, 10.2], atol=1e-6)
    assert len(rec.scans) == 3
    for got, want in zip(rec.scans, pts):
        assert got.shape == (300, 4)
        np.testing.assert_array_equal(got, want.astype(np.float64))


@pytest.mark.parametrize("kind", ["mcap", "sqlite3"])
def test_ros2_big_endian_shuffled_fields_and_padded_rows(tmp_path, kind):
    from minkunext.data.recording import read_recording
    ts = _types(False)
    pts = _points(240, 5)
    pts[:, 3] = np.round(pts[:, 3])  # intensity is stored as uint8 in this layout
    msg = _cloud(ts, 3.5, pts, SHUFFLED_BE, height=4, row_pad=12)
    rec = read_recording(write_bag(tmp_path / "b", kind, [(3.5, msg)]), "/points")
    assert len(rec.scans) == 1
    np.testing.assert_array_equal(rec.scans[0], pts.astype(np.float64))


def test_mcap_file_and_nan_points_dropped(tmp_path):
    from minkunext.data.recording import iter_scans
    ts = _types(False)
    pts = _points(50, 2)
    pts[[3, 17], 1] = np.nan
    write_bag(tmp_path / "c", "mcap", [(1.0, _cloud(ts, 1.0, pts, PADDED))])
    mcap = next((tmp_path / "c").glob("*.mcap"))  # the bare .mcap file, without metadata.yaml
    (t, got), = list(iter_scans(mcap, "/points"))
    assert t == pytest.approx(1.0)
    np.testing.assert_array_equal(got, np.delete(pts, [3, 17], axis=0).astype(np.float64))


def test_missing_topic_and_missing_z_are_clear_errors(tmp_path):
    from minkunext.data.recording import read_recording
    ts = _types(True)
    bag = write_bag(tmp_path / "d.bag", "ros1", [(1.0, _cloud(ts, 1.0, _points(20), NO_Z))],
                    topic="/velodyne_points")
    with pytest.raises(ValueError, match=r"no topic '/points'.*velodyne_points"):
        read_recording(bag, "/points")
    with pytest.raises(ValueError, match=r"/velodyne_points.*lacks field\(s\) \['z'\]"):
        read_recording(bag, "/velodyne_points")
    with pytest.raises(FileNotFoundError, match="nothere.bag"):
        read_recording(tmp_path / "nothere.bag", "/points")


def test_pose_topic_wrong_type_is_a_clear_error(tmp_path):
    from minkunext.data.recording import read_recording
    ts = _types(True)
    bag = write_bag(tmp_path / "e.bag", "ros1", [(1.0, _cloud(ts, 1.0, _points(20), PADDED))])
    with pytest.raises(ValueError, match=r"topic '/points' is sensor_msgs/msg/PointCloud2"):
        read_recording(bag, "/points", pose_topic="/points")


@pytest.mark.parametrize("kind,odometry", [("ros1", False), ("mcap", True)])
def test_pose_topic_interpolated_to_scan_times(tmp_path, kind, odometry):
    from minkunext.data.recording import read_recording
    from scipy.spatial.transform import Rotation
    ts = _types(kind == "ros1")
    # poses at 0, 1, 2 s along x with yaw 0, 0.4, 0.8 rad; scans at 0.5 s and 1.25 s (and one at
    # 5 s, outside the poses, which is dropped)
    poses = [(float(i), yaw_pose(2.0 * i, 0.0, 0.4 * i, z=0.5 * i)) for i in range(3)]
    clouds = [(t, _cloud(ts, t, _points(10, i), PADDED)) for i, t in enumerate([0.5, 1.25, 5.0])]
    rec = read_recording(write_bag(tmp_path / "f.bag" if kind == "ros1" else tmp_path / "f",
                                   kind, clouds, poses, odometry=odometry), "/points", "/pose")
    np.testing.assert_allclose(rec.timestamps, [0.5, 1.25])
    assert len(rec.scans) == 2 and rec.poses.shape == (2, 4, 4)
    np.testing.assert_allclose(rec.poses[:, :3, 3], [[1.0, 0, 0.25], [2.5, 0, 0.625]], atol=1e-9)
    yaw = Rotation.from_matrix(rec.poses[:, :3, :3]).as_euler("zyx")[:, 0]
    np.testing.assert_allclose(yaw, [0.2, 0.5], atol=1e-9)


def test_tf_topic_follows_the_named_child_frame(tmp_path):
    from minkunext.data.recording import read_recording
    ts = _types(False)
    T = ts.types
    pose_at = {t: yaw_pose(2.0 * t, 1.0, 0.3 * t) for t in (0.0, 1.0, 2.0)}

    def tf(t, child, m):
        from scipy.spatial.transform import Rotation
        q = Rotation.from_matrix(m[:3, :3]).as_quat()
        return T["geometry_msgs/msg/TransformStamped"](
            header=_header(ts, t, "map"), child_frame_id=child,
            transform=T["geometry_msgs/msg/Transform"](
                translation=T["geometry_msgs/msg/Vector3"](x=m[0, 3], y=m[1, 3], z=m[2, 3]),
                rotation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3])))

    from rosbags.rosbag2 import StoragePlugin, Writer
    typ, pc2 = "tf2_msgs/msg/TFMessage", "sensor_msgs/msg/PointCloud2"
    with Writer(tmp_path / "tf", version=9, storage_plugin=StoragePlugin.MCAP) as w:
        ctf = w.add_connection("/tf", typ, typestore=ts)
        cpc = w.add_connection("/points", pc2, typestore=ts)
        for t, m in pose_at.items():  # base_link moves; 'wheel' is a decoy child frame
            msg = T[typ](transforms=[tf(t, "wheel", np.eye(4)), tf(t, "base_link", m)])
            w.write(ctf, int(t * 1e9) + 1, ts.serialize_cdr(msg, typ))
        w.write(cpc, int(1.5e9), ts.serialize_cdr(_cloud(ts, 1.5, _points(10), PADDED), pc2))
    rec = read_recording(tmp_path / "tf", "/points", "/tf", pose_frame="base_link")
    np.testing.assert_allclose(rec.poses[0][:3, 3], [3.0, 1.0, 0.0], atol=1e-9)
    with pytest.raises(ValueError, match=r"several frames \['base_link', 'wheel'\]"):
        read_recording(tmp_path / "tf", "/points", "/tf")
    with pytest.raises(ValueError, match=r"no transform to frame 'lidar'"):
        read_recording(tmp_path / "tf", "/points", "/tf", pose_frame="lidar")


def _drive(n: int = 12, step: float = 1.0):
    scene = metric_scene(seed=1)
    gt = np.stack([yaw_pose(step * i - 6.0, 0.3 * np.sin(i / 3), 0.02 * i, z=1.7) for i in range(n)])
    scans = [scan_from(scene, p, max_range=30.0, seed=i) for i, p in enumerate(gt)]
    return gt, scans


def test_odometry_recovers_a_drive():
    pytest.importorskip("kiss_icp")
    from minkunext.data.recording import odometry_poses
    gt, scans = _drive()
    est = odometry_poses(scans)  # voxel 1 m (max_range 100 m): a 0.3 m voxel is too fine here
    rel = np.linalg.inv(gt[0])[None] @ gt  # ground truth relative to the first scan
    err = np.linalg.norm(est[:, :3, 3] - rel[:, :3, 3], axis=1)
    assert err.max() < 0.15, err  # 11 m driven
    assert np.linalg.norm(rel[-1, :3, 3]) > 10.0


@pytest.mark.parametrize("with_poses", [True, False])
def test_recording_to_submaps(tmp_path, with_poses):
    if not with_poses:
        pytest.importorskip("kiss_icp")
    from minkunext.data.pnv.layout import read_locations, read_submap
    from minkunext.data.recording import recording_to_submaps
    from minkunext.data.submaps import SubmapOptions
    ts = _types(False)
    gt, scans = _drive(n=16)
    times = [100.0 + 0.1 * i for i in range(len(scans))]
    clouds = [(t, _cloud(ts, t, np.c_[s, np.zeros(len(s))].astype(np.float32), PADDED))
              for t, s in zip(times, scans)]
    poses = list(zip(times, gt)) if with_poses else None
    bag = write_bag(tmp_path / "g", "mcap", clouds, poses)
    opts = SubmapOptions(length=6.0, spacing=3.0, min_scan_points=50)
    loc = recording_to_submaps(bag, "/points", tmp_path / "out", "run0",
                               pose_topic="/pose" if with_poses else None, options=opts,
                               progress=False)
    assert len(loc.timestamps) == 4  # centres at 3, 6, 9, 12 m of a 15 m drive
    again = read_locations(tmp_path / "out" / "run0" / LOCATIONS_CSV)
    assert list(again.timestamps) == list(loc.timestamps)
    assert all(t.isdigit() for t in loc.timestamps)
    # easting follows the driven x (world x, or the first scan's x axis without poses)
    np.testing.assert_allclose(np.diff(loc.easting), 3.0, atol=0.6)
    sub = read_submap(tmp_path / "out" / "run0" / SUBMAP_DIR / f"{loc.timestamps[0]}.bin")
    assert sub.shape == (4096, 3)
    # refinement anchors: the scan each submap is named after, thinned, with its world pose
    from minkunext.data.anchors import read_anchors
    anchors = read_anchors(tmp_path / "out" / "run0")
    assert sorted(anchors) == sorted(loc.timestamps)
    stamps = [f"{int(round(t * 1e6))}" for t in times]
    for s, (scan, pose) in anchors.items():
        i = stamps.index(s)
        pts = np.load(scan)
        assert scan.parent.name == "anchor_scans" and 0.5 * len(scans[i]) < len(pts) <= len(scans[i])
        want = gt[i] if with_poses else np.linalg.inv(gt[0]) @ gt[i]
        np.testing.assert_allclose(pose[:3, 3], want[:3, 3], atol=1e-6 if with_poses else 0.2)


def test_missing_rosbags_names_the_extra(monkeypatch, tmp_path):
    from minkunext.data import recording
    monkeypatch.setitem(sys.modules, "rosbags.highlevel", None)
    with pytest.raises(ImportError, match=r"minkunext\[ros\]"):
        recording.recording_topics(tmp_path / "x.bag")


def test_missing_kiss_icp_names_the_extra(monkeypatch):
    from minkunext.data import recording
    monkeypatch.setitem(sys.modules, "kiss_icp.kiss_icp", None)
    monkeypatch.setitem(sys.modules, "kiss_icp.config", None)
    with pytest.raises(ImportError, match=r"minkunext\[odometry\]"):
        recording.Odometry()


def test_damaged_recordings_are_clear_errors(tmp_path):
    from minkunext.data.recording import read_recording
    ts = _types(True)
    bag = write_bag(tmp_path / "t.bag", "ros1",
                    [(1.0 + i, _cloud(ts, 1.0 + i, _points(400, i), PADDED)) for i in range(4)])
    data = bag.read_bytes()
    bag.write_bytes(data[: len(data) // 2])  # the index at the end is gone
    with pytest.raises(ValueError, match=r"t.bag: unreadable recording"):
        read_recording(bag, "/points")
    from rosbags.rosbag1 import Writer  # a message whose bytes are not a PointCloud2
    with Writer(tmp_path / "g.bag") as w:
        conn = w.add_connection("/points", "sensor_msgs/msg/PointCloud2", typestore=ts)
        w.write(conn, 10**9, b"\x01\x02\x03")
    with pytest.raises(ValueError, match=r"g.bag: topic '/points': unreadable message"):
        read_recording(tmp_path / "g.bag", "/points")


@pytest.mark.parametrize("kind", ["ros1", "mcap", "sqlite3"])
def test_scan_reader_reads_scans_by_position(tmp_path, kind):
    from minkunext.data.recording import ScanReader
    ts = _types(kind == "ros1")
    pts = [_points(30 + i, i) for i in range(4)]
    # bag times 1, 2, 2, 3 s: two messages share a bag time
    clouds = [(t, _cloud(ts, t, p, PADDED)) for t, p in zip([1.0, 2.0, 2.0, 3.0], pts)]
    bag = write_bag(tmp_path / ("r.bag" if kind == "ros1" else "r"), kind, clouds)
    with ScanReader(bag, "/points") as sr:
        for i in (1, 2, 3, 0, 2, 2):  # forward, back to the start, and the same one twice
            np.testing.assert_array_equal(sr.scan(i), pts[i])
        with pytest.raises(ValueError, match="has no scan 4 \\(it has 4\\)"):
            sr.scan(4)


REAL = __import__("pathlib").Path(__file__).resolve().parents[2] / "shared" / "data" / "real"


@pytest.mark.skipif(not REAL.is_dir(), reason="../shared/data/real absent")
@pytest.mark.shared_data
def test_real_kitti_scans_through_a_bag_and_odometry(tmp_path):
    pytest.importorskip("kiss_icp")
    from minkunext.data.readers import read_points
    from minkunext.data.recording import odometry_poses, read_recording
    from scripts import load_script
    bench = load_script("benchmarks/refine.py")
    ts = _types(False)
    frames = range(6)
    scans = [read_points(REAL / "kitti00" / f"{f:06d}.bin").astype(np.float32) for f in frames]
    layout = ([("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 12, 7)], 16, False)
    bag = write_bag(tmp_path / "kitti", "mcap",
                    [(0.1 * f, _cloud(ts, 0.1 * f, s, layout)) for f, s in zip(frames, scans)])
    rec = read_recording(bag, "/points")
    for got, want in zip(rec.scans, scans):
        np.testing.assert_array_equal(got, want.astype(np.float64))
    est = odometry_poses(rec.scans)
    gt = bench.kitti00_truth(REAL, frames)
    rel = np.stack([np.linalg.inv(gt[0]) @ gt[f] for f in frames])
    err = np.linalg.norm(est[:, :3, 3] - rel[:, :3, 3], axis=1)
    assert np.linalg.norm(rel[-1, :3, 3]) > 3.0 and err.max() < 0.1, err  # measured 0.058 m over 3.6 m


def test_read_transform_and_sensor_to_body(tmp_path):
    from minkunext.data.recording import read_transform
    m = yaw_pose(0.2, -0.1, 0.3, z=1.5)
    (tmp_path / "t.txt").write_text("\n".join(" ".join(map(str, r)) for r in m[:3]))
    np.testing.assert_allclose(read_transform(tmp_path / "t.txt"), m)
    (tmp_path / "bad.txt").write_text("1 0 0 0\n0 2 0 0\n0 0 1 0\n0 0 0 1\n")
    with pytest.raises(ValueError, match="bad.txt: not a rigid transform"):
        read_transform(tmp_path / "bad.txt")
    (tmp_path / "short.txt").write_text("1 2 3\n")
    with pytest.raises(ValueError, match="short.txt: expected 16 numbers"):
        read_transform(tmp_path / "short.txt")
    with pytest.raises(FileNotFoundError, match="none.txt"):
        read_transform(tmp_path / "none.txt")


def test_recording_to_submaps_with_lidar_to_body_extrinsics(tmp_path):
    from minkunext.data.anchors import read_anchors
    from minkunext.data.recording import recording_to_submaps
    from minkunext.data.submaps import SubmapOptions
    ts = _types(True)
    gt, scans = _drive(n=16)  # LiDAR poses
    calib = yaw_pose(1.2, 0.0, np.pi / 2, z=0.8)  # LiDAR -> body: turned and mounted forward
    body = gt @ np.linalg.inv(calib)
    times = [5.0 + 0.1 * i for i in range(len(scans))]
    clouds = [(t, _cloud(ts, t, np.c_[s, np.zeros(len(s))].astype(np.float32), PADDED))
              for t, s in zip(times, scans)]
    bag = write_bag(tmp_path / "x.bag", "ros1", clouds, list(zip(times, body)))
    loc = recording_to_submaps(bag, "/points", tmp_path / "out", "r", pose_topic="/pose",
                               options=SubmapOptions(length=6.0, spacing=3.0, min_scan_points=50),
                               sensor_to_body=calib, progress=False)
    stamps = [f"{int(round(t * 1e6))}" for t in times]
    for s, (_, pose) in read_anchors(tmp_path / "out" / "r").items():
        np.testing.assert_allclose(pose, gt[stamps.index(s)], atol=1e-6)
    idx = [stamps.index(s) for s in loc.timestamps]
    np.testing.assert_allclose(loc.easting, gt[idx, 0, 3], atol=1e-6)
