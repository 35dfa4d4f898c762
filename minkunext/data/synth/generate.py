"""``minkunext synth``: simulate LiDAR runs through a procedural town and write them, through the
same submap builder as real data, as a benchmark of PointNetVLAD's layout (area ``synth``)."""
from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import List, Optional, Union

import numpy as np

from ..pnv.areas import Area, area_to_json
from ..pnv.layout import (LOCATIONS_CSV, SUBMAP_DIR, TRAIN_LOCATIONS_CSV, TRAIN_SUBMAP_DIR,
                         PathLike)
from ...atomic import atomic_write_bytes
from ...outputs import output_lock
from ..frame import SubmapFrame
from ..submaps import SubmapOptions, build_submaps
from .lidar import PushBroomLidar, RayCaster, SpinningLidar, objects_to_triangles, scan, sensor_offset
from .routes import drive, gps_noise, serpentine_loop
from .presets import PRESETS, SynthConfig
from .town import make_town, moving_objects, run_objects

log = logging.getLogger(__name__)


CONFIG_NAME = "synth_config.json"  # the configuration and state (building / done) of a town
PREVOXEL = 0.05  # metres: a submap's accumulated scans keep one point per cell of this size
MIN_SCAN_POINTS = 10  # scans with fewer points are left out of submaps
MAX_WORKERS = 8  # default cap on worker processes (each holds one run's scans in memory)


def synth_area(cfg: SynthConfig, folder: str = "synth") -> Area:
    """The area definition of a generated town (test rectangles around alternate blocks)."""
    town = make_town(cfg.seed, cfg.blocks)
    pitch = town.block + town.road
    centres = [((j + 0.5) * pitch, (i + 0.5) * pitch) for i in range(cfg.blocks)
               for j in range(cfg.blocks) if (i + j) % 2 == 0]
    return Area(name=folder, folder=folder, test_runs=None, test_dir=SUBMAP_DIR,
                test_csv=LOCATIONS_CSV, train_dir=TRAIN_SUBMAP_DIR, train_csv=TRAIN_LOCATIONS_CSV,
                test_centres=tuple(centres),
                test_half_size=0.5 * pitch + 1.0,
                extra={f"sensor/{run_name(r)}": run_sensor(cfg, r) for r in range(cfg.runs)})


def run_name(r: int) -> str:
    return f"run_{r:02d}"


def run_sensor(cfg: SynthConfig, r: int) -> str:
    """The sensor of run ``r``: ``cfg.sensors`` in turn, else ``cfg.sensor``."""
    return cfg.sensors[r % len(cfg.sensors)] if cfg.sensors else cfg.sensor


def _sensor(cfg: SynthConfig, name: Optional[str] = None):
    name = cfg.sensor if name is None else name
    if name == "spinning":
        return SpinningLidar(beams=cfg.beams, azimuths=cfg.azimuths)
    if name == "pushbroom":
        return PushBroomLidar()
    raise ValueError(f"sensor: unknown {name!r}, expected 'spinning' or 'pushbroom'")


def synth_frame(cfg: SynthConfig) -> SubmapFrame:
    """The submap frame of a town's submaps."""
    return SubmapFrame(crop=cfg.crop, scale=cfg.frame_scale)


def submap_options(cfg: SynthConfig, frame: SubmapFrame, spacing: float) -> SubmapOptions:
    """How a town's runs are grouped into submaps every ``spacing`` metres."""
    return SubmapOptions(length=cfg.length, spacing=spacing, min_scan_points=MIN_SCAN_POINTS,
                         frame=frame)


@dataclass(frozen=True)
class SimulatedRun:
    """One run's scans (sensor frame), vehicle poses, times, GPS-reported positions,
    timestamps, sensor-to-vehicle calibration and rays cast."""

    scans: List[np.ndarray]
    poses: np.ndarray
    times: np.ndarray
    reported: np.ndarray
    stamps: List[int]
    calib: np.ndarray
    rays: int


def town_extent(town) -> tuple:
    """The ground quad of a town: one block pitch beyond it on every side."""
    pitch = town.block + town.road
    return (-pitch, -pitch, town.size + pitch, town.size + pitch)


def simulate_run(cfg: SynthConfig, town, r: int, sensor) -> SimulatedRun:
    """Drive run ``r`` through ``town`` and ray-cast every scan of ``sensor`` (seeded by the
    configuration's seed and ``r``: the same scans every call)."""
    rng = np.random.default_rng([cfg.seed, r])
    caster = RayCaster(objects_to_triangles(run_objects(town, r, cfg.seed, cfg.change),
                                            town_extent(town), seed=cfg.seed + r))
    lane = float(rng.choice([1.8, 1.8, 5.0]) + rng.uniform(-0.4, 0.4))
    spacing = cfg.line_spacing if run_sensor(cfg, r) == "pushbroom" else cfg.scan_spacing
    poses, times = drive(serpentine_loop(town), spacing, lane=lane, reverse=bool(r % 2),
                         start=float(rng.uniform(0, 2 * cfg.train_spacing)))
    scans = []
    for pose, t in zip(poses, times):
        moving = moving_objects(town, r, float(t), cfg.seed, cfg.moving)
        scans.append(scan(sensor, caster, pose, moving, rng))
    reported = poses[:, :3, 3].copy()
    reported[:, :2] += gps_noise(len(poses), rng)
    stamps = [1_600_000_000_000_000 + r * 10_000_000_000 + int(t * 1e6) for t in times]
    return SimulatedRun(scans, poses, times, reported, stamps, sensor_offset(sensor),
                        len(poses) * len(sensor.directions()))


def generate_town(out_root: PathLike, preset: Union[str, SynthConfig] = "demo",
                  progress: bool = True, rebuild: bool = False, workers: Optional[int] = 1,
                  **overrides) -> dict:
    """Simulate every run and write the benchmark layout under ``out_root/synth``. Resumable:
    submaps already written by the same configuration are kept. A town of another
    configuration (finished or interrupted) is refused unless ``rebuild``. The configuration is
    recorded in ``synth/synth_config.json`` with ``state: building`` first and ``state: done``
    last. ``workers`` processes build runs side by side (None: :func:`default_workers`); the
    files do not depend on it. Workers are spawned, so a script that asks for more than one
    calls this under ``if __name__ == "__main__":``. Returns timings, counts and ``builders``
    (the ids of the processes that built runs)."""
    if isinstance(preset, str):
        if preset not in PRESETS:
            raise ValueError(f"preset: unknown {preset!r}, expected one of {sorted(PRESETS)}")
        cfg = PRESETS[preset]
    else:
        cfg = preset
    if "sensor" in overrides and "sensors" not in overrides:
        overrides["sensors"] = ()  # one sensor asked for: every run
    cfg = replace(cfg, **overrides)
    if workers is None:
        workers = default_workers(cfg.runs)
    elif isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers: expected an integer >= 1, got {workers!r}")
    workers = min(workers, cfg.runs)
    sensors = {r: _sensor(cfg, run_sensor(cfg, r)) for r in range(cfg.runs)}  # unknown: refused
    frame = synth_frame(cfg)  # a bad frame_scale: refused
    area = synth_area(cfg)
    root = Path(out_root)
    base = root / area.folder
    with output_lock(root, "minkunext synth"):
        _begin_town(base, cfg, rebuild)
        stats = _generate(root, base, cfg, area, sensors, frame, progress, workers)
        _write_town_record(base, cfg, "done")
    return stats


def synth_stats_line(st: dict) -> str:
    """One line of a town generation's counts and rates."""
    per = f" (summed over {st['workers']} workers)" if st.get("workers", 1) > 1 else ""
    line = (f"simulated {st['scans']} scans ({st['rays'] / 1e6:.1f} M rays) in {st['sim_s']:.1f} s"
            f" = {st['scans_per_s']:.1f} scans/s, {st['rays_per_s'] / 1e6:.2f} M rays/s; "
            f"preprocessing {st['prep_s']:.1f} s{per}; {st['test_submaps']} test + "
            f"{st['train_submaps']} training submaps")
    return line + (f"; {st['wall_s']:.1f} s in all" if "wall_s" in st else "")


def _town_record(base: Path) -> Optional[dict]:
    path = base / CONFIG_NAME
    if not path.is_file():
        return None
    try:
        d = json.loads(path.read_text())
    except (ValueError, OSError, UnicodeDecodeError):
        return {"unreadable": True}
    return d if isinstance(d, dict) else {"unreadable": True}


def _write_town_record(base: Path, cfg: SynthConfig, state: str) -> None:
    doc = dict(json.loads(json.dumps(asdict(cfg))), state=state)
    atomic_write_bytes(base / CONFIG_NAME, json.dumps(doc, indent=1).encode())


def _begin_town(base: Path, cfg: SynthConfig, rebuild: bool) -> None:
    """Refuse a town of another configuration (unless ``rebuild``); record this one as begun."""
    old = _town_record(base)
    want = json.loads(json.dumps(asdict(cfg)))
    if old is not None and not rebuild:
        # a record written before a key existed holds that key's default
        was = {**json.loads(json.dumps(asdict(SynthConfig()))),
               **{k: v for k, v in old.items() if k != "state"}} if not old.get("unreadable") \
            else dict(old)
        if was != want:
            diff = ", ".join(f"{k}: {was.get(k)!r} -> {want.get(k)!r}" for k in sorted(
                set(was) | set(want)) if was.get(k) != want.get(k)) or "unreadable record"
            what = "an unfinished town" if old.get("state") == "building" else "a town"
            raise ValueError(f"{base}: holds {what} of another configuration ({diff}); "
                             "rebuild it (rebuild=True, synth --rebuild) or write elsewhere")
    base.mkdir(parents=True, exist_ok=True)
    _write_town_record(base, cfg, "building")


def usable_cpus() -> int:
    """CPUs this process may run on (its affinity where the OS says, else the machine's)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def default_workers(runs: int) -> int:
    """Worker processes of a town: a run each, at most the usable CPUs and MAX_WORKERS."""
    return max(1, min(runs, usable_cpus(), MAX_WORKERS))


def _generate(root: Path, base: Path, cfg: SynthConfig, area: Area, sensors: dict,
              frame: SubmapFrame, progress: bool, workers: int) -> dict:
    atomic_write_bytes(base / "area.json", area_to_json(area))
    stats = {"rays": 0, "scans": 0, "sim_s": 0.0, "prep_s": 0.0, "test_submaps": 0,
             "train_submaps": 0, "rebuilt": 0, "builders": []}
    t0 = time.perf_counter()
    if workers == 1:
        town = make_town(cfg.seed, cfg.blocks)
        for r in range(cfg.runs):
            _add(stats, _build_run(root, area, cfg, town, r, sensors[r], frame, progress))
    else:  # runs are independent (each seeded by the town's seed and its index)
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed
        from tqdm import tqdm
        ctx = multiprocessing.get_context("spawn")  # no fork of a threaded parent
        with ProcessPoolExecutor(workers, mp_context=ctx) as pool:
            jobs = [pool.submit(_build_run_job, root, area, cfg, r, frame)
                    for r in range(cfg.runs)]
            with tqdm(total=cfg.runs, desc=f"runs ({workers} workers)", unit="run",
                      disable=not progress) as bar:
                for job in as_completed(jobs):
                    _add(stats, job.result())  # a run's error is raised here
                    bar.update(1)
    stats["wall_s"] = time.perf_counter() - t0
    stats["workers"] = workers
    stats["builders"] = sorted(set(stats["builders"]))  # ids of the processes that built runs
    stats["rays_per_s"] = stats["rays"] / max(stats["sim_s"], 1e-9)
    stats["scans_per_s"] = stats["scans"] / max(stats["sim_s"], 1e-9)
    stats["area"] = area
    return stats


def _add(stats: dict, part: dict) -> None:
    for k, v in part.items():
        stats[k] += v


def _build_run_job(root: Path, area: Area, cfg: SynthConfig, r: int, frame: SubmapFrame) -> dict:
    """:func:`_build_run` in a worker process (no progress bars: the parent counts runs)."""
    return _build_run(root, area, cfg, make_town(cfg.seed, cfg.blocks), r,
                      _sensor(cfg, run_sensor(cfg, r)), frame, False)


def _build_run(root: Path, area: Area, cfg: SynthConfig, town, r: int, sensor,
               frame: SubmapFrame, progress: bool) -> dict:
    """Simulate run ``r`` and write its test and training submaps; its counts and seconds."""
    run = run_name(r)
    t0 = time.perf_counter()
    sim = simulate_run(cfg, town, r, sensor)
    t1 = time.perf_counter()
    out = {"rays": sim.rays, "scans": len(sim.poses), "sim_s": t1 - t0, "test_submaps": 0,
           "train_submaps": 0, "rebuilt": 0, "builders": [os.getpid()]}
    memo: dict = {}
    for subdir, csv_name, spacing, key in (
            (SUBMAP_DIR, LOCATIONS_CSV, cfg.test_spacing, "test"),
            (TRAIN_SUBMAP_DIR, TRAIN_LOCATIONS_CSV, cfg.train_spacing, "train")):
        opts = submap_options(cfg, frame, spacing)
        counts: dict = {}  # resume keeps only files still as this configuration wrote
        loc = build_submaps([_const(s) for s in sim.scans], sim.poses, root / area.folder,
                            run, timestamps=sim.stamps, options=opts,
                            sensor_to_world=sim.calib, csv_name=csv_name, subdir=subdir,
                            skip_bad=True, progress=progress,
                            reported_positions=sim.reported, prevoxel=PREVOXEL, memo=memo,
                            rebuild=True, counts=counts, source={"synth": asdict(cfg)})
        out["rebuilt"] += counts.get("changed", 0)
        out[f"{key}_submaps"] += len(loc)
    out["prep_s"] = time.perf_counter() - t1
    return out


def _const(points: np.ndarray):
    return lambda: points
