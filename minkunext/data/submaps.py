"""Submap builder: accumulate scans along a trajectory into local submaps every ``spacing`` metres
of travel, turn each into a benchmark-style submap and write the benchmark layout (run folder,
``.bin`` per submap, location CSV), resumably and atomically."""
from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from ..atomic import atomic_write_bytes
from .checksums import BuildJournal, file_digest
from .frame import SubmapFrame
from .pnv.layout import (LOCATIONS_CSV, SUBMAP_DIR, Locations, PathLike, read_submap,
                         write_locations, write_submap)
from .preprocess import pack_cells
from .readers import check_rotations, read_points

log = logging.getLogger(__name__)
MAX_CENTRES = 1e7  # submap centres along one trajectory (finer spacings are a unit mistake)
RECORD_VERSION = 2  # 2: the record's state (building / done) and per-file build ids

# KITTI poses are of the left camera (x right, y down, z forward); a Velodyne point (x forward,
# y left, z up) is, up to the small calibration offsets, cam = (-y, -z, x). World z-up = (x, z, -y).
KITTI_VELO_TO_CAM = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]], float)
KITTI_CAM_TO_ZUP = np.array([[1, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]], float)

ScanSource = Union[PathLike, Callable[[], np.ndarray]]


@dataclass(frozen=True)
class SubmapOptions:
    """How scans along a trajectory are grouped into submaps; ``frame`` turns each group into
    a submap."""

    length: float = 20.0  # metres of trajectory accumulated into one submap
    spacing: float = 10.0  # metres of travel between submap centres
    frame: SubmapFrame = field(default_factory=SubmapFrame)
    min_scan_points: int = 100

    def __post_init__(self) -> None:
        for name in ("length", "spacing"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise ValueError(f"{name}: expected a positive number of metres, got {v!r}")
        if not isinstance(self.frame, SubmapFrame):
            raise ValueError(f"frame: expected a SubmapFrame, got {type(self.frame).__name__}")

    def to_dict(self) -> dict:
        return {"length": float(self.length), "spacing": float(self.spacing),
                "min_scan_points": int(self.min_scan_points), "frame": self.frame.to_dict()}


def trajectory_distance(positions: np.ndarray) -> np.ndarray:
    """Cumulative distance travelled at every pose [N]."""
    steps = np.linalg.norm(np.diff(positions[:, :2], axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def centre_scans(distance: np.ndarray, centre: float, length: float) -> Tuple[np.ndarray, int]:
    """The scans of the submap centred ``centre`` m along the run (within ``length / 2`` of it)
    and its middle scan, the one nearest the centre (-1 when there is none)."""
    members = np.nonzero(np.abs(distance - centre) <= length / 2)[0]
    if len(members) == 0:
        return members, -1
    return members, int(members[np.argmin(np.abs(distance[members] - centre))])


def submap_centres(distance: np.ndarray, length: float, spacing: float) -> np.ndarray:
    """Distances along the trajectory at which submaps are centred."""
    total = float(distance[-1]) if len(distance) else 0.0
    if total < length:
        raise ValueError(f"poses: trajectory of {total:.1f} m is shorter than one submap "
                         f"({length} m)")
    count = (total - length) / spacing + 1
    if count > MAX_CENTRES:
        raise ValueError(f"spacing: {spacing:g} m between submaps gives {count:.3g} submaps along "
                         f"{total:.1f} m of trajectory (at most {MAX_CENTRES:.0e}); expected "
                         "metres, e.g. 10")
    return np.arange(length / 2, total - length / 2 + 1e-9, spacing)


def _load_scan(src: ScanSource, fmt: Optional[str] = None,
               counts: Optional[dict] = None) -> np.ndarray:
    pts = src() if callable(src) else read_points(src, fmt=fmt, counts=counts)
    return np.asarray(pts, dtype=np.float64)


def build_submaps(scans: Sequence[ScanSource], poses: np.ndarray, out_root: PathLike,
                  run_dir: str, timestamps: Optional[Sequence] = None,
                  options: SubmapOptions = SubmapOptions(), sensor_to_world: Optional[np.ndarray] = None,
                  world_fix: Optional[np.ndarray] = None, csv_name: str = LOCATIONS_CSV,
                  subdir: str = SUBMAP_DIR, skip_bad: bool = False,
                  progress: bool = True, reported_positions: Optional[np.ndarray] = None,
                  prevoxel: Optional[float] = 0.05, memo: Optional[dict] = None,
                  rebuild: bool = False, fmt: Optional[str] = None,
                  counts: Optional[dict] = None, source: Optional[dict] = None) -> Locations:
    """Write submaps of one run to ``out_root/run_dir/subdir`` and its CSV; returns the locations.

    ``poses`` [N, 4, 4] map scan i to the world; ``sensor_to_world`` (pose-frame calibration,
    e.g. :data:`KITTI_VELO_TO_CAM`) is applied first and ``world_fix`` (e.g.
    :data:`KITTI_CAM_TO_ZUP`) after, so that the world is z-up.

    Resumable: ``subdir.build.json`` records the build options, ``state: building`` before the
    first submap and ``state: done`` only once every submap, the CSV and the checksums
    (``subdir.sha256.json``, each file's size, SHA-256 and build id recorded as it lands) are
    written. A later call with the same options keeps every submap file that is still exactly
    what a build with these options wrote (and verifies: size, finite, in [-1, 1]) and builds
    the rest, so an interrupted rebuild is finished by the next run. Over submaps of other
    options (finished or not) it refuses, unless ``rebuild``.
    ``source``: what the scans come from where the options do not tell it (a simulation's
    configuration), recorded with them. Scan files are read with :func:`read_points` (``fmt``: their .bin layout); ``counts``
    accumulates the points read and the no-return points dropped.
    """
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"poses: expected [N, 4, 4], got {poses.shape}")
    if len(poses) != len(scans):
        raise ValueError(f"poses: {len(poses)} poses for {len(scans)} scans")
    if not np.isfinite(poses).all():
        bad = np.nonzero(~np.isfinite(poses).reshape(len(poses), -1).all(1))[0]
        raise ValueError(f"poses: non-finite values in pose(s) {bad[:5].tolist()}")
    check_rotations(poses, "poses")
    if timestamps is not None and len(timestamps) != len(scans):
        raise ValueError(f"timestamps: {len(timestamps)} for {len(scans)} scans")
    stamps = [str(t) for t in (timestamps if timestamps is not None else range(len(scans)))]
    dup = _first_duplicate(stamps)
    if dup is not None:
        raise ValueError(f"timestamps: {dup!r} appears more than once (submap names must be "
                         "unique)")
    calib = np.eye(4) if sensor_to_world is None else np.asarray(sensor_to_world, float)
    fix = np.eye(4) if world_fix is None else np.asarray(world_fix, float)
    world = fix[None] @ poses @ calib[None]
    pos = world[:, :3, 3]
    if reported_positions is not None and len(reported_positions) != len(scans):
        raise ValueError(f"reported_positions: {len(reported_positions)} for {len(scans)} scans")
    report = pos if reported_positions is None else np.asarray(reported_positions, float)
    dist = trajectory_distance(pos)
    centres = submap_centres(dist, options.length, options.spacing)
    out_dir = Path(out_root) / run_dir
    csv_path = out_dir / csv_name
    record = build_record(options, world, stamps, prevoxel, source)
    state = _begin_build(out_dir, subdir, record, rebuild, csv_path)
    folder, bid, journal = out_dir / subdir, state["build"], state["journal"]
    known, written = state["known"], {}
    frame = options.frame
    cache: dict = {}
    rows: List[tuple] = []
    emitted: set = set()
    it = centres
    if progress:
        from tqdm import tqdm
        it = tqdm(centres, desc=f"submaps {run_dir}", unit="submap")
    for c in it:
        members, mid = centre_scans(dist, c, options.length)
        if len(members) == 0:
            log.warning("no scan within %.1f m of the submap centre at %.1f m", options.length / 2, c)
            continue
        stamp = stamps[mid]
        if stamp in emitted:  # a gap in the trajectory: two centres share their nearest scan
            continue
        emitted.add(stamp)
        target = out_dir / subdir / f"{stamp}.bin"
        row = (stamp, float(report[mid, 1]), float(report[mid, 0]))  # northing y, easting x
        name = target.name
        if journal.matches(folder, name, known.get(name), bid) or (
                state["legacy"] and name not in known):
            if _verified(target, frame.num_points):
                written[name] = known[name] if name in known else None
                rows.append(row)
                continue
        elif name in known and known[name][2] == bid:
            counts_damaged(counts)
        key = (mid, round(float(c), 6))
        if memo is not None and key in memo:  # built by an earlier call over the same scans
            sub = memo[key]
        else:
            try:
                sub = frame.apply(_accumulate(scans, members, cache, world, pos[mid], options,
                                              skip_bad, prevoxel, (fmt, counts)))
            except ValueError as e:
                if not skip_bad:
                    raise ValueError(f"submap at {c:.1f} m (scan {stamp}): {e}") from None
                log.warning("skipping submap at %.1f m (scan %s): %s", c, stamp, e)
                continue
            if memo is not None:
                memo[key] = sub
        write_submap(target, sub)
        written[name] = journal.landed(folder, name, bid) + [bid]
        rows.append(row)
    loc = Locations([r[0] for r in rows], np.array([r[1] for r in rows]),
                    np.array([r[2] for r in rows]))
    write_locations(csv_path, loc)
    _finish_build(out_dir, subdir, record, journal, written, known)
    return loc


def counts_damaged(counts: Optional[dict]) -> None:
    """Count a file this build had written that no longer matches (rebuilt)."""
    if counts is not None:
        counts["changed"] = counts.get("changed", 0) + 1


def _first_duplicate(items: Sequence[str]) -> Optional[str]:
    seen: set = set()
    for x in items:
        if x in seen:
            return x
        seen.add(x)
    return None


def build_record(options: SubmapOptions, world: np.ndarray, stamps: Sequence[str],
                 prevoxel: Optional[float], source: Optional[dict] = None) -> dict:
    """What determines a run's submaps: options, frame, prevoxel, a digest of the world
    poses and timestamps, and (where given) what the scans come from, e.g. a simulation's
    configuration."""
    h = hashlib.sha256(np.ascontiguousarray(np.round(world, 9)).tobytes())
    h.update("\n".join(stamps).encode())
    rec = {"version": RECORD_VERSION, "options": options.to_dict(),
           "prevoxel": None if prevoxel is None else float(prevoxel),
           "trajectory_sha256": h.hexdigest()}
    if source is not None:
        rec["source"] = json.loads(json.dumps(source))
    return rec


def record_path(out_dir: Path, subdir: str) -> Path:
    """The build record of a run's submap folder: ``<run>/<subdir>.build.json``."""
    return out_dir / f"{subdir}.build.json"


def sums_path(out_dir: Path, subdir: str) -> Path:
    """The checksums of a run's submaps: ``<run>/<subdir>.sha256.json``."""
    return out_dir / f"{subdir}.sha256.json"


def _what_is_built(record: dict) -> dict:
    """A record without its state and version: what the submaps are built from."""
    return {k: v for k, v in record.items() if k not in ("state", "version")}


def build_id(record: dict) -> str:
    """A short hash of what a record says the submaps are built from."""
    text = json.dumps(_what_is_built(record), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def read_record(out_dir: Path, subdir: str) -> Optional[dict]:
    """The build record of a run's submap folder (None: none; ``{"unreadable": True}``)."""
    path = record_path(out_dir, subdir)
    if not path.is_file():
        return None
    try:
        old = json.loads(path.read_text())
    except (ValueError, OSError, UnicodeDecodeError):
        return {"unreadable": True}
    return old if isinstance(old, dict) else {"unreadable": True}


def build_finished(out_dir: Path, subdir: str) -> bool:
    """Whether a run's submap folder holds a completed build (record ``state: done``, or a record
    of a version before states)."""
    old = read_record(out_dir, subdir)
    return bool(old) and "unreadable" not in old and old.get("state", "done") == "done"


def _write_record(out_dir: Path, subdir: str, record: dict, state: str) -> None:
    doc = dict(record, version=RECORD_VERSION, state=state)
    atomic_write_bytes(record_path(out_dir, subdir),
                       (json.dumps(doc, indent=1, sort_keys=True) + "\n").encode())


def _begin_build(out_dir: Path, subdir: str, record: dict, rebuild: bool,
                 csv_path: Optional[Path] = None) -> dict:
    """Check this build against the folder's record (refusing other options unless
    ``rebuild``), then record it as begun; the location CSV of a build of other options is
    removed (written again when this one completes), so that no reader takes a half-rebuilt
    run for a finished one. Returns the build id, the journal, the files it knows and whether
    files of a record before states may be reused as they are."""
    folder = out_dir / subdir
    existing = folder.is_dir() and any(folder.glob("*.bin"))
    old = read_record(out_dir, subdir)
    same = old is not None and _what_is_built(old) == _what_is_built(record)
    if not same and existing and not rebuild:
        if old is None:
            why = "no build record (made by another tool or an older version)"
        elif old.get("unreadable"):
            why = "an unreadable build record"
        else:
            diff = _record_diff(_what_is_built(old), _what_is_built(record))
            unfinished = old.get("state") == "building"
            why = (f"other options ({diff})" if not unfinished else
                   f"other options, an unfinished build ({diff}): run again with those options "
                   "to finish it, or")
        raise ValueError(f"{folder}: holds submaps built with {why}; rebuild them (rebuild=True, "
                         "prepare --rebuild) or write elsewhere")
    journal = BuildJournal(sums_path(out_dir, subdir))
    known = journal.read()
    legacy = same and "state" not in old  # a finished record of a version before states
    if legacy:
        known = {n: v[:2] + [build_id(record) if v[2] is None else v[2]]
                 for n, v in known.items()}
    _write_record(out_dir, subdir, record, "building")
    if not same and csv_path is not None and csv_path.is_file():
        csv_path.unlink()
    return {"build": build_id(record), "journal": journal, "known": known, "legacy": legacy}


def _finish_build(out_dir: Path, subdir: str, record: dict, journal: BuildJournal,
                  written: Dict[str, Optional[list]], known: Dict[str, list]) -> None:
    """Commit a completed build: checksums of its files, files of other builds that it does not
    use removed, then the record ``state: done`` (last)."""
    folder = out_dir / subdir
    files = {}
    for name, entry in written.items():
        files[name] = entry if entry is not None else file_digest(folder / name) + [
            build_id(record)]
    journal.commit(files)
    for name in set(known) - set(written):  # written by an earlier build, not part of this one
        p = folder / name
        if Path(name).name == name and p.is_file():
            p.unlink()
    _write_record(out_dir, subdir, record, "done")


def _record_diff(old: dict, new: dict, prefix: str = "") -> str:
    out = []
    for k in sorted(set(old) | set(new)):
        a, b = old.get(k), new.get(k)
        if isinstance(a, dict) and isinstance(b, dict):
            sub = _record_diff(a, b, f"{prefix}{k}.")
            if sub:
                out.append(sub)
        elif a != b:
            out.append(f"{prefix}{k}: {a!r} -> {b!r}" if "sha" not in k else f"{prefix}{k} differs")
    return ", ".join(out)


def _verified(path: Path, num_points: int) -> bool:
    """A submap file that is complete and valid (size, finite, within [-1, 1])."""
    if not path.is_file():
        return False
    try:
        pts = read_submap(path, num_points)
    except ValueError:
        log.warning("%s: damaged, rebuilding it", path)
        return False
    if np.abs(pts).max() > 1.0 + 1e-9:
        log.warning("%s: points outside [-1, 1], rebuilding it", path)
        return False
    return True


def _accumulate(scans, members, cache: dict, world: np.ndarray, centre: np.ndarray,
                options: SubmapOptions, skip_bad: bool, prevoxel: Optional[float],
                reading: tuple = (None, None)) -> np.ndarray:
    """Points of the scans ``members`` in the world frame around ``centre`` (cropped, thinned)."""
    clouds = []
    for i in members:
        if i not in cache:  # the scan in the world frame, kept for the submaps it overlaps
            pts = _checked_scan(scans[i], i, options, skip_bad, reading)
            cache[i] = None if pts is None else pts[:, :3] @ world[i, :3, :3].T + world[i, :3, 3]
        if cache[i] is None:
            continue
        xyz = cache[i] - centre
        if options.frame.crop is not None:  # the frame crops again; this keeps the cloud small
            c = options.frame.crop
            xyz = xyz[(np.abs(xyz[:, 0]) <= c) & (np.abs(xyz[:, 1]) <= c)]
        clouds.append(xyz)
    for i in [k for k in cache if k < members[0]]:
        del cache[i]  # scans behind the window are not needed again
    cloud = np.concatenate(clouds) if clouds else np.zeros((0, 3))
    if prevoxel and len(cloud):
        _, first = np.unique(pack_cells(np.floor(cloud / prevoxel).astype(np.int64)),
                             return_index=True)
        cloud = cloud[np.sort(first)]
    return cloud


def _checked_scan(src: ScanSource, i: int, options: SubmapOptions, skip_bad: bool,
                  reading: tuple = (None, None)):
    name = src if not callable(src) else f"scan {i}"
    try:
        pts = _load_scan(src, *reading)
        if pts.ndim != 2 or pts.shape[1] < 3:
            raise ValueError(f"{name}: expected points [N, 3+], got {pts.shape}")
        if len(pts) < options.min_scan_points:
            raise ValueError(f"{name}: {len(pts)} points (empty or nearly empty scan)")
        if not np.isfinite(pts[:, :3]).all():
            raise ValueError(f"{name}: contains NaN or Inf")
        return pts
    except (ValueError, FileNotFoundError, IsADirectoryError) as e:
        if not skip_bad:
            raise
        log.warning("skipping %s", e)
        return None
