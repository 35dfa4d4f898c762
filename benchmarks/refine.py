"""6-DoF refinement on the real pairs in ../shared/data/real: translation / rotation error and time.

- velodyne_pair: registered against its known relative transform (fastgicp_relative.txt);
- kitti00: frames 0, 5, 15 against the ground-truth poses (poses_subset.csv, camera frame, turned
  into the Velodyne frame with sequence 00's calibration), as recorded and with the query turned
  by 150 degrees about its z axis (a revisit from the opposite heading, with known truth);
- kitti_revisit: the two scans from opposite headings; the poses of these scans are not in
  poses_subset.csv (its frames 720 and 1500 lie 220 m apart), so the check is that the two
  registration directions agree, and the heading / distance found.

Run: python benchmarks/refine.py [--threads 1] [--repeat 3]"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from minkunext.data.readers import read_points, read_pose_csv
from minkunext.mapping.refine import RefineOptions, pose_errors, register, yaw_matrix

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
# KITTI odometry sequence 00 calib.txt "Tr" (Velodyne -> left camera)
KITTI00_TR = np.array([
    [4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03, -1.198459927713e-02],
    [-7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01, -5.403984729748e-02],
    [9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03, -2.921968648686e-01],
    [0.0, 0.0, 0.0, 1.0]])


def kitti00_truth(data: Path, frames) -> dict:
    """Velodyne poses of ``frames`` from the camera-frame ground truth."""
    _, poses = read_pose_csv(data / "kitti00" / "poses_subset.csv")
    index = np.loadtxt(data / "kitti00" / "poses_subset.csv", delimiter=",", skiprows=1,
                       usecols=0).astype(int).tolist()
    inv = np.linalg.inv(KITTI00_TR)
    return {f: inv @ poses[index.index(f)] @ KITTI00_TR for f in frames}


def timed(query, target, options, repeat):
    """(result, median wall s, median CPU s of this process) of ``repeat`` registrations."""
    wall, cpu, r = [], [], None
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        r = register(query, target, options=options)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return r, (float(np.median(wall)), float(np.median(cpu)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(REAL))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    data = Path(args.data)
    if not data.is_dir():
        sys.exit(f"{data}: real data folder not found")
    sys.path.insert(0, __file__.rsplit("/", 1)[0])
    from _common import machine_line  # here, so that tests can import kitti00_truth cleanly
    opts = RefineOptions(num_threads=args.threads)
    print(machine_line(), f"small-gicp threads {args.threads}")
    print(f"{'pair':34s} {'dist m':>7s} {'t err m':>8s} {'r err deg':>9s} {'fitness':>7s} "
          f"{'rmse m':>6s} {'wall s':>6s} {'cpu s':>5s}")

    def row(name, dist, terr, rerr, r, sec):
        print(f"{name:34s} {dist:7.2f} {terr:8.3f} {rerr:9.3f} {r.fitness:7.3f} {r.rmse:6.3f} "
              f"{sec[0]:6.2f} {sec[1]:5.2f}")

    d = data / "velodyne_pair"
    a = read_points(d / "fastgicp_251370668.pcd")
    b = read_points(d / "fastgicp_251371071.pcd")
    truth = np.loadtxt(d / "fastgicp_relative.txt")  # maps the second scan into the first
    r, sec = timed(b, a, opts, args.repeat)
    row("velodyne_pair", np.linalg.norm(truth[:3, 3]), *pose_errors(r.transform, truth), r, sec)

    frames = (0, 5, 15)
    poses = kitti00_truth(data, frames)
    scans = {f: read_points(data / "kitti00" / f"{f:06d}.bin") for f in frames}
    for q, m in ((5, 0), (15, 0), (15, 5)):
        truth = np.linalg.inv(poses[m]) @ poses[q]
        for yaw in (0.0, 150.0):
            turn = yaw_matrix(np.radians(yaw))
            query = scans[q][:, :3] @ turn[:3, :3].T
            r, sec = timed(query, scans[m], opts, args.repeat)
            row(f"kitti00 {q:>2d} -> {m:>2d}, query turned {yaw:3.0f} deg",
                np.linalg.norm(truth[:3, 3]), *pose_errors(r.transform, truth @ np.linalg.inv(turn)),
                r, sec)

    d = data / "kitti_revisit"
    a, b = read_points(d / "000720.bin"), read_points(d / "001500.bin")
    ab, sec = timed(a, b, opts, args.repeat)
    ba, _ = timed(b, a, opts, 1)
    terr, rerr = pose_errors(ab.transform, np.linalg.inv(ba.transform))
    yaw = np.degrees(np.arctan2(ab.transform[1, 0], ab.transform[0, 0]))
    row("kitti_revisit 720 -> 1500 vs 1500->720", np.linalg.norm(ab.transform[:3, 3]), terr, rerr,
        ab, sec)
    print(f"kitti_revisit: heading difference found {yaw:.1f} deg, distance "
          f"{np.linalg.norm(ab.transform[:2, 3]):.2f} m (README: about 150 deg, 2.4 m)")


if __name__ == "__main__":
    main()
