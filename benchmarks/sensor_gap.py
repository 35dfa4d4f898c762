"""The sensor gap of a town that records two sensors (bench: spinning and push-broom runs).

Per sensor, over its training submaps (as the networks see them: normalised to [-1, 1], fixed
point count): spread of x / y / z, the share of points near the lowest height (ground), mean
nearest-neighbour distance (density), occupied cells of the network's input grid (how many
distinct points survive quantisation), and the occupancy of the coarse training-free grid.
Then how separable the two sensors are from the coarse occupancy descriptor alone (nearest
class mean, held-out half): near 100 % means every submap says which sensor made it. Last, the
training-free occupancy grid's AR@1 when the database and the queries come from different
sensors (same places, other sensor) beside the same-sensor figure.

``--coverage N``: how much of a place both sensors see, in the world frame, before the frame's
resampling and normalisation. At N places along a spinning run's test submaps, the submaps of
the town's runs are built again from their simulated scans (the generator's scans, cropped and
thinned by the submap builder, ground removed by the frame's rule), the nearest test submap of
other runs is taken for each place, and the occupied voxels are compared: the share of the
spinning submap's voxels that the other submap also occupies, the reverse share and the IoU,
push-broom (cross-sensor) against another spinning run (within-sensor). With a generated
``--town`` its configuration is used and every rebuilt query submap, normalised, is checked
against the town's file.

Run: python benchmarks/sensor_gap.py --town BENCH [--cell 0.01] [--max 600] [--json FILE]
     python benchmarks/sensor_gap.py (--town BENCH | --preset bench) --coverage 100
         [--voxel 0.5 1] [--match submap|pose] [--json FILE]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from _common import machine_line  # noqa: E402

if TYPE_CHECKING:
    from minkunext.data.synth.generate import SimulatedRun
    from minkunext.data.synth.presets import SynthConfig


def submap_stats(cloud: np.ndarray, cell: float, occupancy: np.ndarray) -> Dict[str, float]:
    """Shape and density figures of one normalised submap (``occupancy``: its coarse occupancy
    descriptor)."""
    z = cloud[:, 2]
    d, _ = cKDTree(cloud).query(cloud, k=2)
    cells = np.unique(np.floor(cloud / cell).astype(np.int64), axis=0)
    return {"std_x": float(cloud[:, 0].std()), "std_y": float(cloud[:, 1].std()),
            "std_z": float(z.std()), "ground_share": float((z < z.min() + 0.1).mean()),
            "nn_distance": float(d[:, 1].mean()), "occupied_cells": float(len(cells)),
            "coarse_cells_used": float((occupancy > 0).sum())}


def separability(a: np.ndarray, b: np.ndarray, seed: int = 0) -> float:
    """Held-out accuracy of a nearest-class-mean classifier telling descriptors of a from b."""
    rng = np.random.default_rng(seed)
    ia, ib = rng.permutation(len(a)), rng.permutation(len(b))
    ta, tb = a[ia[: len(a) // 2]], b[ib[: len(b) // 2]]
    va, vb = a[ia[len(a) // 2:]], b[ib[len(b) // 2:]]
    ma, mb = ta.mean(0), tb.mean(0)

    def says_a(x):
        return np.linalg.norm(x - ma, axis=1) < np.linalg.norm(x - mb, axis=1)
    return float((says_a(va).sum() + (~says_a(vb)).sum()) / (len(va) + len(vb)))


VOXEL_BITS = 21  # bits of each voxel index in a packed key (about +-1e6 voxels)


def voxel_keys(points: np.ndarray, size: float) -> np.ndarray:
    """Sorted int64 keys of the voxels of edge ``size`` (metres, world grid) that the points
    occupy: the same key for the same voxel in every cloud."""
    ijk = np.floor(np.asarray(points, dtype=np.float64)[:, :3] / size).astype(np.int64)
    ijk += 1 << (VOXEL_BITS - 1)
    if len(ijk) and (ijk.min() < 0 or ijk.max() >= 1 << VOXEL_BITS):
        raise ValueError(f"points: beyond {1 << (VOXEL_BITS - 1)} voxels of {size} m from the "
                         "origin")
    return np.unique((ijk[:, 0] << 2 * VOXEL_BITS) | (ijk[:, 1] << VOXEL_BITS) | ijk[:, 2])


def voxel_shares(a: np.ndarray, b: np.ndarray) -> Dict[str, float]:
    """Of voxel key sets a and b: the share of a's voxels that b also occupies (``a_in_b``),
    the reverse share (``b_in_a``) and the IoU (NaN where a set is empty)."""
    both = len(np.intersect1d(a, b, assume_unique=True))
    union = len(a) + len(b) - both
    return {"a_in_b": both / len(a) if len(a) else float("nan"),
            "b_in_a": both / len(b) if len(b) else float("nan"),
            "iou": both / union if union else float("nan")}


class RunSubmaps:
    """A simulated run's submaps as the generator builds them, in the world frame."""

    def __init__(self, cfg: SynthConfig, sim: SimulatedRun) -> None:
        from minkunext.data.submaps import trajectory_distance
        from minkunext.data.synth.generate import _const, synth_frame
        self.cfg, self.sim, self.frame = cfg, sim, synth_frame(cfg)
        self.world = sim.poses @ sim.calib[None]
        self.dist = trajectory_distance(self.world[:, :3, 3])
        self.scans = [_const(x) for x in sim.scans]

    def centres(self, spacing: float) -> List[Tuple[float, int]]:
        """(distance along the run, middle scan) of the submaps the builder centres every
        ``spacing`` m (a centre whose middle scan an earlier one took: left out, as it does)."""
        from minkunext.data.submaps import centre_scans, submap_centres
        out, seen = [], set()
        for c in submap_centres(self.dist, self.cfg.length, spacing):
            members, mid = centre_scans(self.dist, c, self.cfg.length)
            if len(members) and mid not in seen:
                seen.add(mid)
                out.append((float(c), mid))
        return out

    def build(self, centre: float, mid: int) -> Tuple[np.ndarray, Optional[np.ndarray]]:
        """The submap centred ``centre`` m along the run at scan ``mid``: its world-frame points
        after crop and ground removal (before the frame's resampling), and the normalised submap
        the generator writes from them (None where it skips the submap)."""
        from minkunext.data.submaps import _accumulate, centre_scans
        from minkunext.data.synth.generate import PREVOXEL, submap_options
        opts = submap_options(self.cfg, self.frame, self.cfg.test_spacing)
        members, _ = centre_scans(self.dist, centre, self.cfg.length)
        origin = self.world[mid, :3, 3]
        local = _accumulate(self.scans, members, {}, self.world, origin, opts, True, PREVOXEL)
        try:  # an empty cloud, or nothing within the crop: nothing kept, nothing written
            xyz = self.frame.select(local)
        except ValueError:
            return np.empty((0, 3)), None
        try:
            written = self.frame.scale_to_unit(xyz)
        except ValueError:  # too few points left: the generator skips the submap
            written = None
        return xyz + origin, written

    def xy(self, mid: int) -> np.ndarray:
        """World x, y of the sensor at scan ``mid``."""
        return self.world[mid, :2, 3]


def comparison_runs(cfg: SynthConfig, query: int) -> List[Tuple[int, str, bool]]:
    """(run, "within" / "cross", same direction as ``query``) of the runs a place of spinning
    run ``query`` is compared with: per kind and direction, the first such run of the town."""
    from minkunext.data.synth.generate import run_sensor
    out = []
    for kind, sensor in (("within", "spinning"), ("cross", "pushbroom")):
        for same in (True, False):
            runs = [r for r in range(cfg.runs) if r != query and run_sensor(cfg, r) == sensor
                    and (r % 2 == query % 2) == same]
            if runs:
                out.append((runs[0], kind, same))
    return out


def sensor_coverage(cfg: Union[str, SynthConfig], places: int,
                    voxels: Sequence[float] = (0.5, 1.0), match: str = "submap",
                    town: Optional[Path] = None,
                    log: Optional[Callable[[str], None]] = None) -> List[dict]:
    """Per place of the first spinning run's test submaps (``places`` of them, evenly along the
    run): the occupied voxel keys (:func:`voxel_keys`, per voxel size) of its world-frame submap
    and of each comparison run's (:func:`comparison_runs`: another spinning run, within-sensor,
    and a push-broom run, cross-sensor, of each direction), and per comparison run the shares
    (:func:`voxel_shares`; ``query_in_other``: the share of the spinning submap's voxels that the
    other also occupies), the two voxel counts and the distance between the two places.
    ``match``: the other run's nearest test submap the generator writes
    (``submap``) or a submap centred on its pose nearest to the place (``pose``). ``town``: a
    generated town of ``cfg``, whose query submap files are compared with the rebuilt ones
    (``written_matches`` of each place)."""
    from minkunext.data.pnv.layout import SUBMAP_DIR, read_submap
    from minkunext.data.synth.generate import (PRESETS, _sensor, run_name, run_sensor,
                                               simulate_run)
    from minkunext.data.synth.town import make_town
    if isinstance(cfg, str):
        cfg = PRESETS[cfg]
    if places < 1:
        raise ValueError(f"places: expected >= 1, got {places}")
    if match not in ("submap", "pose"):
        raise ValueError(f"match: expected 'submap' or 'pose', got {match!r}")
    say = log or (lambda msg: None)
    spinning = [r for r in range(cfg.runs) if run_sensor(cfg, r) == "spinning"]
    if not spinning:
        raise ValueError("the town has no spinning run")
    query = spinning[0]
    others = comparison_runs(cfg, query)
    if not any(kind == "cross" for _, kind, _ in others):
        raise ValueError("the town has no push-broom run")
    town_layout = make_town(cfg.seed, cfg.blocks)

    def run_submaps(r: int) -> RunSubmaps:
        return RunSubmaps(cfg, simulate_run(cfg, town_layout, r, _sensor(cfg, run_sensor(cfg, r))))

    q = run_submaps(query)
    centres = q.centres(cfg.test_spacing)
    starts = np.unique(np.linspace(0, len(centres), min(places, len(centres)),
                                   endpoint=False).astype(int))
    rows = []
    for a, b in zip(starts, list(starts[1:]) + [len(centres)]):
        for k in range(a, b):  # the first submap from here that the generator writes
            c, mid = centres[k]
            pts, written = q.build(c, mid)
            if written is not None:
                break
        else:
            continue
        row = {"place": int(k), "stamp": q.sim.stamps[mid], "xy": q.xy(mid).tolist(),
               "voxels": {v: {run_name(query): voxel_keys(pts, v)} for v in voxels},
               "pairs": []}
        if town is not None:
            path = Path(town) / "synth" / run_name(query) / SUBMAP_DIR / f"{q.sim.stamps[mid]}.bin"
            row["written_matches"] = bool(path.is_file() and np.array_equal(
                read_submap(path, q.frame.num_points), written))
        rows.append(row)
    say(f"{run_name(query)}: {len(centres)} test submap centres, {len(rows)} places")
    del q
    for r, kind, same in others:
        o = run_submaps(r)
        centres = o.centres(cfg.test_spacing)
        cxy = np.array([o.xy(mid) for _, mid in centres])
        for row in rows:
            place = np.asarray(row["xy"])
            if match == "pose":
                j = int(np.argmin(np.linalg.norm(o.world[:, :2, 3] - place, axis=1)))
                half = cfg.length / 2
                cands = [(float(np.clip(o.dist[j], half, o.dist[-1] - half)), j)]
            else:
                order = np.argsort(np.linalg.norm(cxy - place, axis=1))
                cands = [centres[i] for i in order[:8]]
            for c, mid in cands:
                pts, written = o.build(c, mid)
                if written is not None or match == "pose":
                    break
            else:
                continue
            pair = {"run": run_name(r), "sensor": run_sensor(cfg, r), "kind": kind,
                    "same_direction": same, "offset_m": float(np.linalg.norm(o.xy(mid) - place)),
                    "shares": {}, "voxels": {}}
            for v in voxels:
                keys = voxel_keys(pts, v)
                row["voxels"][v][run_name(r)] = keys
                s = voxel_shares(row["voxels"][v][run_name(query)], keys)
                pair["shares"][v] = {"query_in_other": s["a_in_b"],
                                     "other_in_query": s["b_in_a"], "iou": s["iou"]}
                pair["voxels"][v] = (len(row["voxels"][v][run_name(query)]), len(keys))
            row["pairs"].append(pair)
        say(f"{run_name(r)} ({kind}-sensor, {'same' if same else 'opposite'} direction): done")
    return rows


def coverage_table(rows: List[dict], voxels: Sequence[float]) -> List[str]:
    """Markdown lines: per voxel size and comparison (cross / within-sensor, all and per
    direction), the median [quartiles] of the shares over the places."""
    def cell(x: List[float]) -> str:
        x = np.asarray(x, float)
        x = x[np.isfinite(x)]
        if not len(x):
            return "-"
        lo, med, hi = np.percentile(x * 100, [25, 50, 75])
        return f"{med:.1f} [{lo:.1f}, {hi:.1f}]"
    out = ["| voxel | comparison | pairs | spinning voxels also in other (%) | other's voxels "
           "also in spinning (%) | IoU (%) | voxels: spinning / other | centre offset (m) |",
           "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    groups = [("cross", None), ("within", None), ("cross", True), ("within", True),
              ("cross", False), ("within", False)]
    for v in voxels:
        for kind, same in groups:
            pairs = [p for row in rows for p in row["pairs"] if p["kind"] == kind
                     and (same is None or p["same_direction"] == same)]
            if not pairs:
                continue
            name = {"cross": "cross-sensor (push-broom)", "within": "within-sensor (spinning)"}[kind]
            if same is not None:
                name += ", " + ("same direction" if same else "opposite direction")
            off = np.array([p["offset_m"] for p in pairs])
            f = [[p["shares"][v][k] for p in pairs]
                 for k in ("query_in_other", "other_in_query", "iou")]
            n = [np.median([p["voxels"][v][k] for p in pairs]) for k in (0, 1)]
            out.append(f"| {v:g} m | {name} | {len(pairs)} | {cell(f[0])} | {cell(f[1])} | "
                       f"{cell(f[2])} | {n[0]:.0f} / {n[1]:.0f} | {np.median(off):.1f} |")
    return out


def occupancy_recall_by_sensor(town: Path, area, describe=None) -> Dict[Tuple[str, str], dict]:
    """Recall of the coarse occupancy descriptor (or ``describe(cloud)``) for every (database
    sensor, query sensor) (:func:`minkunext.evaluation.sensors.recall_by_sensor`): the
    evaluation sets of every test run are built and described once."""
    from dataclasses import replace

    from minkunext.data.pnv import build_evaluation_sets, read_submap
    from minkunext.data.pnv.layout import list_runs
    from minkunext.data.pnv.sensors import run_sensors
    from minkunext.evaluation.difficulty import occupancy_descriptor
    from minkunext.evaluation.sensors import recall_by_sensor
    sensor_of = run_sensors(area)
    runs = list_runs(town, area, area.test_runs)
    db, q = build_evaluation_sets(town, replace(area, test_runs=tuple(runs)))
    desc: Dict[str, np.ndarray] = {}

    def d(entry):
        p = entry["query"]
        if p not in desc:
            desc[p] = (describe or occupancy_descriptor)(read_submap(town / p,
                                                                     area.points_per_submap))
        return desc[p]
    dd = [[d(s[k]) for k in sorted(s)] for s in db]
    dim = len(next(x for s in dd for x in s))
    dd = [np.array(s).reshape(len(s), dim) for s in dd]
    qd = [np.array([d(s[k]) for k in sorted(s)]).reshape(len(s), dim) for s in q]
    return recall_by_sensor(db, q, dd, qd, [sensor_of.get(r) for r in runs])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--town", help="a generated town (with --coverage: its configuration)")
    ap.add_argument("--cell", type=float, default=0.01, help="network input cell (normalised units)")
    ap.add_argument("--max", type=int, default=600, help="submaps per sensor at most")
    ap.add_argument("--json", help="also write the figures here")
    ap.add_argument("--coverage", type=int, metavar="N",
                    help="world-frame voxel coverage of the two sensors at N places instead")
    ap.add_argument("--preset", help="with --coverage and no --town: the town's synth preset")
    ap.add_argument("--voxel", type=float, nargs="+", default=[0.5, 1.0],
                    help="with --coverage: voxel sizes in metres (default: 0.5 1)")
    ap.add_argument("--match", choices=["submap", "pose"], default="submap",
                    help="with --coverage: the other run's nearest test submap, or a submap "
                         "centred on its nearest pose")
    args = ap.parse_args()
    if args.coverage is not None:
        if args.coverage < 1:
            ap.error(f"--coverage: expected a number of places >= 1, got {args.coverage}")
        coverage_main(args)
        return
    if not args.town:
        ap.error("--town is required (or --coverage N with --preset)")
    from minkunext.data.pnv import read_submap
    from minkunext.data.pnv.areas import find_area
    from minkunext.data.pnv.sensors import run_sensors
    from minkunext.data.pnv.tuples import area_training_tuples
    from minkunext.evaluation.difficulty import occupancy_descriptor
    print(machine_line())
    town = Path(args.town)
    area = find_area(town)
    sensors = sorted(set(run_sensors(area).values()))
    if len(sensors) < 2:
        sys.exit(f"{town}: records {sensors or 'no'} sensor(s); the gap needs two")
    rng = np.random.default_rng(0)
    stats: Dict[str, Dict[str, List[float]]] = {}
    occ: Dict[str, np.ndarray] = {}
    for s in sensors:
        ts = area_training_tuples(town, area, sensor=s)
        pick = rng.permutation(len(ts))[: args.max]
        rows, descs = [], []
        for i in pick:
            cloud = read_submap(town / ts.paths[i], area.points_per_submap)
            descs.append(occupancy_descriptor(cloud))
            rows.append(submap_stats(cloud, args.cell, descs[-1]))
        stats[s] = {k: [r[k] for r in rows] for k in rows[0]}
        occ[s] = np.array(descs)
        print(f"{s}: {len(ts)} training submaps, {len(pick)} measured")
    keys = list(next(iter(stats.values())))
    print("\n| figure (mean [p10, p90]) | " + " | ".join(sensors) + " |")
    print("| --- | " + " | ".join("---" for _ in sensors) + " |")
    for k in keys:
        cells = []
        for s in sensors:
            v = np.array(stats[s][k])
            cells.append(f"{v.mean():.4g} [{np.percentile(v, 10):.3g}, {np.percentile(v, 90):.3g}]")
        print(f"| {k} | " + " | ".join(cells) + " |")
    sep = separability(occ[sensors[0]], occ[sensors[1]])
    print(f"\nsensor told from the coarse occupancy descriptor (nearest class mean, held-out "
          f"half): {sep * 100:.1f} % correct (50 %: indistinguishable)")
    z = [np.array(stats[s]["std_z"])[:, None] for s in sensors]
    sep_z = separability(*z)
    print(f"sensor told from the height spread (std_z) alone: {sep_z * 100:.1f} % correct")
    recall = {}
    for (a, b), r in occupancy_recall_by_sensor(town, area).items():
        recall[f"db {a} / queries {b}"] = ar1 = float(r["ar@1"])
        print(f"occupancy grid AR@1, database {a}, queries {b}: {ar1:.1f} %")
    if args.json:
        Path(args.json).write_text(json.dumps({"machine": machine_line(), "stats": stats,
                                               "separability": sep, "separability_std_z": sep_z,
                                               "occupancy_ar@1": recall},
                                              indent=1))


def coverage_main(args: argparse.Namespace) -> None:
    """``--coverage N``: the voxel coverage table of a town (``--town``'s configuration, else
    ``--preset``'s)."""
    import time

    from minkunext.data.synth.generate import CONFIG_NAME, PRESETS
    from minkunext.data.synth.presets import SynthConfig
    if args.town:
        rec = json.loads((Path(args.town) / "synth" / CONFIG_NAME).read_text())
        rec = {k: tuple(v) if isinstance(v, list) else v for k, v in rec.items() if k != "state"}
        cfg, town, name = SynthConfig(**rec), Path(args.town), args.town
    elif args.preset in PRESETS:
        cfg, town, name = PRESETS[args.preset], None, f"preset {args.preset}"
    else:
        sys.exit(f"--coverage: give --town or --preset (one of {sorted(PRESETS)})")
    print(machine_line())
    t0 = time.perf_counter()
    rows = sensor_coverage(cfg, args.coverage, args.voxel, args.match, town,
                           log=lambda m: print(f"[{time.perf_counter() - t0:.0f} s] {m}",
                                               flush=True))
    print(f"\n{name}: {len(rows)} places of the first spinning run, other runs' nearest "
          f"{'test submap' if args.match == 'submap' else 'pose'}; median [quartiles] over the "
          f"pairs, {time.perf_counter() - t0:.0f} s\n")
    print("\n".join(coverage_table(rows, args.voxel)))
    if town is not None:
        same = sum(r["written_matches"] for r in rows)
        print(f"\nrebuilt query submaps identical to the town's files: {same} of {len(rows)}")
    if args.json:
        Path(args.json).write_text(json.dumps({
            "machine": machine_line(), "town": name, "match": args.match,
            "places": [{k: v for k, v in r.items() if k != "voxels"} for r in rows]}, indent=1))


if __name__ == "__main__":
    main()
