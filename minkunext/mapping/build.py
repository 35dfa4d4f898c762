"""Building place maps: from benchmark-layout run folders (submaps + location CSV), or from metric
scans + poses through the submap builder (the entry point a recording reader uses)."""
from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np
from torch import nn

from ..data.frame import SubmapFrame, read_frame
from ..data.pnv.layout import PathLike, read_locations, read_submaps
from ..data.submaps import ScanSource, SubmapOptions, build_submaps, record_path
from ..embedding import embed_clouds
from .map import IndexOptions, PlaceMap, new_meta

log = logging.getLogger(__name__)

DEFAULT_SUBDIR, DEFAULT_CSV = "pointcloud_20m", "pointcloud_locations_20m.csv"


def read_run_folder(run_dir: PathLike, subdir: str = DEFAULT_SUBDIR, csv: str = DEFAULT_CSV,
                    frame: Optional[SubmapFrame] = None
                    ) -> Tuple[List[Path], np.ndarray, Optional[dict], Optional[dict]]:
    """(submap files, positions [N, 2] northing/easting, frame dict, submap options dict) of a
    run folder; the frame and options come from the folder's build record when it has one
    (``frame`` overrides / supplies the frame)."""
    run = Path(run_dir)
    if not run.is_dir():
        raise FileNotFoundError(f"{run}: run folder not found")
    csv_path = run / csv
    if not csv_path.is_file():
        raise FileNotFoundError(f"{csv_path}: no location CSV in {run} (a map needs the position "
                                "of every submap; give --csv if it has another name)")
    loc = read_locations(csv_path)
    if len(loc) == 0:
        raise ValueError(f"{csv_path}: no rows (no submap positions)")
    files = [run / subdir / f"{t}.bin" for t in loc.timestamps]
    rec_frame, options = None, None
    rec = record_path(run, subdir)
    if rec.is_file():
        rec_frame = read_frame(rec).to_dict()
        try:
            d = json.loads(rec.read_text())["options"]
            options = {k: v for k, v in d.items() if k != "frame"}
        except (ValueError, KeyError, TypeError) as e:
            raise ValueError(f"{rec}: unreadable build record ({e})") from None
    if frame is not None:
        if rec_frame is not None and frame.to_dict() != rec_frame:
            raise ValueError(f"{rec}: submaps were built in frame {rec_frame}, not the frame "
                             f"given {frame.to_dict()}")
        rec_frame = frame.to_dict()
    return files, loc.xy, rec_frame, options


def embed_files(model: nn.Module, files: Sequence[Path], num_points: Optional[int] = 4096,
                batch_size: int = 16, chunk: int = 256, device=None, skip_bad: bool = False,
                progress: bool = False,
                precision: str = "fp32") -> Tuple[np.ndarray, List[int], List[str]]:
    """Descriptors of benchmark submap files, read ``chunk`` at a time; returns (descriptors of
    the readable files, their positions in ``files``, messages of the skipped ones)."""
    out, kept, skipped = [], [], []
    for s in range(0, len(files), chunk):
        clouds, got, bad = read_submaps(files[s:s + chunk], num_points, skip_bad)
        kept += [s + i for i in got]
        skipped += bad
        if clouds:
            out.append(_checked(embed_clouds(model, clouds, batch_size=batch_size, device=device,
                                             precision=precision,
                                             progress=progress), [files[i] for i in
                                                                  kept[-len(clouds):]]))
    dim = int(getattr(model, "descriptor_dim", 0))
    return (np.concatenate(out) if out else np.zeros((0, dim), np.float32)), kept, skipped


def _checked(desc: np.ndarray, files: Sequence[Path]) -> np.ndarray:
    bad = np.nonzero(~np.isfinite(desc).all(1))[0]
    if len(bad):
        raise ValueError(f"{files[bad[0]]}: the model gives a non-finite descriptor "
                         f"({len(bad)} of {len(files)} submaps; damaged weights?)")
    return desc


def map_from_runs(model: nn.Module, run_dirs: Sequence[PathLike], checkpoint: Optional[PathLike]
                  = None, subdir: str = DEFAULT_SUBDIR, csv: str = DEFAULT_CSV,
                  index: IndexOptions = IndexOptions(), frame: Optional[SubmapFrame] = None,
                  relative_to: Optional[PathLike] = None, batch_size: int = 16, device=None,
                  skip_bad: bool = False, progress: bool = False,
                  num_points: Optional[int] = None,
                  precision: str = "fp32") -> Tuple[PlaceMap, List[str]]:
    """A map of the submaps of benchmark run folders (every run with the same frame and submap
    options); returns (map, skipped-file messages). Sources are stored relative to
    ``relative_to`` when given (maps that carry their submaps), else absolute. ``num_points``
    per submap: the frame's, else this (default 4096)."""
    if not run_dirs:
        raise ValueError("run_dirs: no run folder given")
    files, positions, frames, options = [], [], [], []
    for r in run_dirs:
        f, p, fr, op = read_run_folder(r, subdir, csv, frame)
        files += f
        positions.append(p)
        frames.append(fr)
        options.append(op)
    for r, fr, op in zip(run_dirs[1:], frames[1:], options[1:]):
        if fr != frames[0] or op != options[0]:
            raise ValueError(f"{r}: submaps built with other parameters than {run_dirs[0]} "
                             f"({fr}, {op} vs {frames[0]}, {options[0]})")
    if frames[0] is not None:
        if num_points is not None and num_points != frames[0]["num_points"]:
            raise ValueError(f"num_points: {num_points}, but the submaps' frame has "
                             f"{frames[0]['num_points']}")
        num_points = frames[0]["num_points"]
    num_points = 4096 if num_points is None else int(num_points)
    desc, kept, skipped = embed_files(model, files, num_points, batch_size, device=device,
                                      skip_bad=skip_bad, progress=progress, precision=precision)
    if not kept:
        raise ValueError(f"{run_dirs[0]}: no readable submap to map")
    pos = np.concatenate(positions)[kept]
    base = None if relative_to is None else Path(relative_to).resolve()
    sources = [_source(files[i], base) for i in kept]
    meta = new_meta(model, checkpoint, frames[0], options[0], index, desc.shape[1])
    meta["num_points"] = num_points
    return PlaceMap(desc, pos, sources, meta), skipped


def _source(path: Path, base: Optional[Path]) -> str:
    p = path.resolve()
    if base is not None:
        try:
            return str(p.relative_to(base))
        except ValueError:
            pass
    return str(p)


def map_from_scans(model: nn.Module, scans: Sequence[ScanSource], poses: np.ndarray,
                   map_dir: PathLike, run: str = "run", checkpoint: Optional[PathLike] = None,
                   options: SubmapOptions = SubmapOptions(), timestamps: Optional[Sequence] = None,
                   index: IndexOptions = IndexOptions(), sensor_to_world: Optional[np.ndarray] =
                   None, world_fix: Optional[np.ndarray] = None, batch_size: int = 16,
                   device=None, skip_bad: bool = False, progress: bool = False,
                   precision: str = "fp32") -> Tuple[PlaceMap, List[str]]:
    """A map of metric scans [Mi, 3+] (files or callables) with poses [N, 4, 4] (sensor to a z-up
    world): submaps are built into ``map_dir/submaps/<run>`` (resumable) and embedded. A
    recording reader (ROS bags) calls this with its scans and poses."""
    root = Path(map_dir) / "submaps"
    build_submaps(scans, poses, root, run, timestamps=timestamps, options=options,
                  sensor_to_world=sensor_to_world, world_fix=world_fix, csv_name=DEFAULT_CSV,
                  subdir=DEFAULT_SUBDIR, skip_bad=skip_bad, progress=progress)
    return map_from_runs(model, [root / run], checkpoint, index=index, relative_to=map_dir,
                         batch_size=batch_size, device=device, skip_bad=skip_bad,
                         progress=progress, precision=precision)


def add_to_map(existing: Optional[PlaceMap], new: PlaceMap) -> PlaceMap:
    """``new`` alone, or appended to ``existing`` (refused if made otherwise; the index options
    of the existing map are kept)."""
    if existing is None:
        return new
    if existing.meta.get("index") != new.meta.get("index"):
        new.meta = dict(new.meta, index=existing.meta["index"])
    return existing.extend(new)


def describe(pm: PlaceMap) -> Dict[str, Any]:
    """A one-look summary of a map."""
    m = pm.meta
    return {"entries": len(pm), "model": m["model"]["name"], "descriptor_dim": m["descriptor_dim"],
            "index": m["index"]["kind"], "frame": m.get("frame")}
