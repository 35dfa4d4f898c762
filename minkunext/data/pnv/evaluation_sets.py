"""Evaluation sets (database and queries per test run) in the published pickles' structure."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Dict, List, Tuple, Union

import numpy as np
from scipy.spatial import cKDTree

from ..safe_pickle import dump, safe_load
from .areas import Area, get_area
from .layout import PathLike, in_test_region, list_runs, read_locations, submap_path

EvalSets = List[Dict[int, dict]]


def build_evaluation_sets(benchmark_root: PathLike, area: Union[str, Area],
                          check_files: bool = True) -> Tuple[EvalSets, EvalSets]:
    """(database_sets, query_sets) of an area: lists over test runs of dicts index ->
    {'query': relative path, 'northing', 'easting'} (queries also: other run index -> database
    indices within the area's eval radius). With the area's ``database_margin`` a run's database
    holds only its submaps within that margin of a test rectangle. Reads only the location
    CSVs."""
    area = get_area(area)
    root = Path(benchmark_root)
    runs = list_runs(root, area, area.test_runs)
    if not runs:
        raise FileNotFoundError(f"{root / area.folder}: none of the test runs of {area.name!r}")
    databases, queries, positions = [], [], []
    for run in runs:
        loc = read_locations(root / area.folder / run / area.test_csv)
        db, qs = {}, {}
        is_query = np.ones(len(loc), bool) if area.all_queries else in_test_region(
            area, loc.northing, loc.easting)
        rows = np.arange(len(loc))
        if area.database_margin is not None:  # only submaps near the test rectangles
            near = replace(area, test_half_size=area.test_half_size + area.database_margin)
            rows = rows[in_test_region(near, loc.northing, loc.easting) | is_query]
        xy = loc.xy[rows]
        for i, r in enumerate(rows):
            t = loc.timestamps[r]
            rel = submap_path(area, run, area.test_dir, t)
            if check_files and not (root / rel).is_file():
                raise FileNotFoundError(f"{root / rel}: submap listed in "
                                        f"{root / area.folder / run / area.test_csv} not found")
            entry = {"query": rel, "northing": float(loc.northing[r]),
                     "easting": float(loc.easting[r])}
            db[i] = entry
            if is_query[r]:
                qs[len(qs)] = dict(entry)
        databases.append(db)
        queries.append(qs)
        positions.append(xy)
    trees = [cKDTree(p) if len(p) else None for p in positions]
    for j, qs in enumerate(queries):
        if not qs:
            continue
        qxy = np.array([[q["northing"], q["easting"]] for q in qs.values()])
        for i, tree in enumerate(trees):
            if i == j:
                continue
            hits = tree.query_ball_point(qxy, r=area.eval_radius) if tree is not None else [
                []] * len(qxy)
            for q, h in zip(qs.values(), hits):
                q[i] = sorted(int(v) for v in h)
    return databases, queries


def save_evaluation_sets(database_sets: EvalSets, query_sets: EvalSets, out_dir: PathLike,
                         area_name: str) -> Tuple[Path, Path]:
    """Write ``<area>_evaluation_database.pickle`` / ``_query.pickle`` (published format)."""
    out = Path(out_dir)
    db, q = out / f"{area_name}_evaluation_database.pickle", out / f"{area_name}_evaluation_query.pickle"
    dump(database_sets, db)
    dump(query_sets, q)
    return db, q


def _check_sets(obj, path: Path, is_query: bool) -> EvalSets:
    if not isinstance(obj, list) or not all(isinstance(d, dict) for d in obj):
        raise ValueError(f"{path}: expected a list over runs of dicts")
    for r, d in enumerate(obj):
        for k, v in d.items():
            if not isinstance(v, dict) or not {"query", "northing", "easting"} <= set(v):
                raise ValueError(f"{path}: run {r} entry {k}: expected query/northing/easting")
            if is_query:
                for other, pos in v.items():
                    if isinstance(other, int) and not isinstance(pos, list):
                        raise ValueError(f"{path}: run {r} entry {k}: positives of run {other} "
                                         "are not a list")
    return obj


def load_evaluation_sets(database_pickle: PathLike, query_pickle: PathLike) -> Tuple[EvalSets, EvalSets]:
    """Read published evaluation pickles through the restricted unpickler."""
    db = _check_sets(safe_load(database_pickle), Path(database_pickle), False)
    q = _check_sets(safe_load(query_pickle), Path(query_pickle), True)
    if len(db) != len(q):
        raise ValueError(f"{query_pickle}: {len(q)} runs but the database has {len(db)}")
    return db, q
