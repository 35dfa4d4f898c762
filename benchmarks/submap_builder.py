"""Submap-builder throughput on real KITTI scans (../shared/data/real/kitti00), laid along a
straight 0.7 m-per-frame trajectory as KITTI 00 is driven, 20 m submaps every 10 m.
Run: python benchmarks/submap_builder.py [--scans 300]"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from minkunext.data.preprocess import ground_fraction, ground_mask
from minkunext.data.readers import read_points
from minkunext.data.submaps import SubmapOptions, build_submaps

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from _common import machine_line  # noqa: E402

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / "kitti00"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scans", type=int, default=300)
    ap.add_argument("--data", default=str(REAL))
    args = ap.parse_args()
    print(machine_line())
    files = sorted(Path(args.data).glob("*.bin"))
    if not files:
        sys.exit(f"{args.data}: no KITTI scans")
    t0 = time.perf_counter()
    real = [read_points(f) for f in files]
    t_read = (time.perf_counter() - t0) / len(files)
    for f, pts in zip(files, real):
        g = ground_mask(pts[:, :3])
        print(f"{f.name}: {len(pts)} points, ground removed {100 * g.mean():.1f} %, ground left "
              f"in the 0.25 m band {100 * ground_fraction(pts[:, :3], pts[~g, :3]):.2f} %")
    poses = np.tile(np.eye(4), (args.scans, 1, 1))
    poses[:, 0, 3] = np.arange(args.scans) * 0.7
    srcs = [(lambda p=real[i % len(real)]: p) for i in range(args.scans)]
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        loc = build_submaps(srcs, poses, d, "run", options=SubmapOptions(), progress=False)
        dt = time.perf_counter() - t0
    rate = args.scans / (dt + t_read * args.scans)
    print(f"{args.scans} scans -> {len(loc)} submaps in {dt:.1f} s (+ {t_read * 1e3:.0f} ms to "
          f"read a scan): {rate:.1f} scans/s; a 4,541-scan sequence like KITTI 00: "
          f"{4541 / rate / 60:.1f} min")


if __name__ == "__main__":
    main()
