"""The sensor gap of a town that records two sensors (bench: spinning and push-broom runs).

Per sensor, over its training submaps (as the networks see them: normalised to [-1, 1], fixed
point count): spread of x / y / z, the share of points near the lowest height (ground), mean
nearest-neighbour distance (density), occupied cells of the network's input grid (how many
distinct points survive quantisation), and the occupancy of the coarse training-free grid.
Then how separable the two sensors are from the coarse occupancy descriptor alone (nearest
class mean, held-out half): near 100 % means every submap says which sensor made it. Last, the
training-free occupancy grid's AR@1 when the database and the queries come from different
sensors (same places, other sensor) beside the same-sensor figure.

Run: python benchmarks/sensor_gap.py --town BENCH [--cell 0.01] [--max 600] [--json FILE]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Dict, List, Tuple

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from _common import machine_line  # noqa: E402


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


def occupancy_recall_by_sensor(town: Path, area, describe=None) -> Dict[Tuple[str, str], float]:
    """AR@1 of the coarse occupancy descriptor (or ``describe(cloud)``) for every (database
    sensor, query sensor): the evaluation sets of every test run are built and described once;
    for each pair of sensors the true neighbours of the other pairs of runs are dropped, so the
    protocol skips them."""
    from dataclasses import replace

    from minkunext.data.pnv import build_evaluation_sets, read_submap
    from minkunext.data.pnv.layout import list_runs
    from minkunext.data.pnv.sensors import run_sensors
    from minkunext.evaluation.difficulty import occupancy_descriptor
    from minkunext.evaluation.recall import evaluate_descriptors
    sensor_of = run_sensors(area)
    runs = list_runs(town, area, area.test_runs)
    sensors = [sensor_of.get(r) for r in runs]
    db, q = build_evaluation_sets(town, replace(area, test_runs=tuple(runs)))
    desc: Dict[str, np.ndarray] = {}

    def d(entry):
        p = entry["query"]
        if p not in desc:
            desc[p] = (describe or occupancy_descriptor)(read_submap(town / p,
                                                                     area.points_per_submap))
        return desc[p]
    dd = [np.array([d(s[k]) for k in sorted(s)]).reshape(len(s), -1) for s in db]
    qd = [np.array([d(s[k]) for k in sorted(s)]).reshape(len(s), -1) for s in q]
    out = {}
    for db_sensor in sorted({s for s in sensors if s}):
        for q_sensor in sorted({s for s in sensors if s}):
            kept = [{k: {key: (v if not isinstance(key, int) or (
                         sensors[j] == q_sensor and sensors[key] == db_sensor) else [])
                         for key, v in entry.items()} for k, entry in qs.items()}
                    for j, qs in enumerate(q)]
            out[(db_sensor, q_sensor)] = float(evaluate_descriptors(db, kept, dd, qd)["ar@1"])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--town", required=True)
    ap.add_argument("--cell", type=float, default=0.01, help="network input cell (normalised units)")
    ap.add_argument("--max", type=int, default=600, help="submaps per sensor at most")
    ap.add_argument("--json", help="also write the figures here")
    args = ap.parse_args()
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
    for (a, b), ar1 in occupancy_recall_by_sensor(town, area).items():
        recall[f"db {a} / queries {b}"] = ar1
        print(f"occupancy grid AR@1, database {a}, queries {b}: {ar1:.1f} %")
    if args.json:
        Path(args.json).write_text(json.dumps({"machine": machine_line(), "stats": stats,
                                               "separability": sep, "separability_std_z": sep_z,
                                               "occupancy_ar@1": recall},
                                              indent=1))


if __name__ == "__main__":
    main()
