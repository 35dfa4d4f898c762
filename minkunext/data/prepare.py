"""``minkunext prepare`` as a library function: a folder of scans and a pose file -> one run of
benchmark submaps (scan discovery, pose-format detection, frames by name, checksums)."""
from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Optional, Sequence, Union

from .checksums import drop_damaged, record_digests
from .pnv.layout import PathLike
from .readers import list_scans, read_poses
from .submaps import (KITTI_CAM_TO_ZUP, KITTI_VELO_TO_CAM, SubmapOptions, build_submaps,
                      record_path)

log = logging.getLogger(__name__)


def frame_of_name(path: PathLike) -> int:
    """The frame number a scan file is named by (``000123.bin`` -> 123)."""
    stem = Path(path).name.split(".")[0]
    if not stem.isdigit():
        raise ValueError(f"{path}: name is not a frame number (needed by frames_from_names)")
    return int(stem)


def prepare_run(scans: Union[PathLike, Sequence[PathLike]], poses: PathLike, out_root: PathLike,
                run: str, options: SubmapOptions = SubmapOptions(), kitti: bool = False,
                frames_from_names: bool = False, fmt: Optional[str] = None,
                csv_name: str = "pointcloud_locations_20m.csv", subdir: str = "pointcloud_20m",
                skip_bad: bool = False, rebuild: bool = False, progress: bool = True) -> dict:
    """``minkunext prepare``: scans (a folder or files) and their poses (a KITTI pose file or a
    pose CSV) -> the run's submaps and location CSV. Scan i takes pose i, or with
    ``frames_from_names`` the pose of the frame its file is named by (by the CSV's ``frame``
    column where it has one). ``kitti``: KITTI camera-frame poses of Velodyne scans.
    Submaps whose size or SHA-256 differs from what the last run wrote are rebuilt.
    Returns {'locations', 'scans', 'points', 'no_return', 'changed', 'record'}."""
    files = (list_scans(scans) if isinstance(scans, (str, os.PathLike)) else
             [Path(f) for f in scans])
    if not files:
        raise ValueError("scans: no scan files given")
    table = read_poses(poses)
    if frames_from_names:
        table = table.select([frame_of_name(f) for f in files], [str(f) for f in files])
    elif len(table) != len(files):
        raise ValueError(f"{poses}: {len(table)} poses for {len(files)} scans in {scans} (if the "
                         "scans are named by frame number, use frames_from_names / "
                         "--frames-from-names)")
    elif table.frames is not None:  # never give a scan named by a frame another frame's pose
        for f, frame in zip(files, table.frames):
            stem = Path(f).name.split(".")[0]
            if stem.isdigit() and int(stem) != int(frame):
                raise ValueError(f"{f}: named frame {int(stem)} but would take the pose of frame "
                                 f"{int(frame)} (row order of {poses}); use frames_from_names / "
                                 "--frames-from-names")
    stamps = [str(int(round(t * 1e6))) for t in table.times]
    calib = (KITTI_VELO_TO_CAM, KITTI_CAM_TO_ZUP) if kitti else (None, None)
    counts: dict = {}
    folder = Path(out_root) / run / subdir
    sums = Path(out_root) / run / f"{subdir}.sha256.json"  # files as written by the last run
    rebuilt = drop_damaged(folder, sums)
    loc = build_submaps(files, table.poses, out_root, run, timestamps=stamps, options=options,
                        sensor_to_world=calib[0], world_fix=calib[1], csv_name=csv_name,
                        subdir=subdir, skip_bad=skip_bad, progress=progress, rebuild=rebuild,
                        fmt=fmt, counts=counts)
    record_digests(folder, [f"{t}.bin" for t in loc.timestamps], sums)
    if counts.get("no_return"):
        log.info("dropped %d no-return points at (0, 0, 0) of %d read", counts["no_return"],
                 counts["points"])
    return {"locations": loc, "scans": len(files), "points": counts.get("points", 0),
            "no_return": counts.get("no_return", 0), "changed": len(rebuilt),
            "record": record_path(Path(out_root) / run, subdir)}
