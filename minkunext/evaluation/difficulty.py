"""Is a generated benchmark hard enough? A trivial descriptor (coarse occupancy grid) must stay
well below 100 % AR@1, while submaps of the same place in two runs overlap far more than
submaps 50 m apart (geometric overlap score)."""
from __future__ import annotations

from typing import Dict

import numpy as np
from scipy.spatial import cKDTree

from ..data.pnv.areas import Area
from ..data.pnv.evaluation_sets import build_evaluation_sets
from ..data.pnv.layout import PathLike, read_submap
from .recall import evaluate_descriptors


def occupancy_descriptor(cloud: np.ndarray, bins: int = 8, layers: int = 4) -> np.ndarray:
    """Fraction of points in each cell of a bins x bins x layers grid over [-1, 1]^3."""
    idx = np.clip(((cloud + 1) / 2 * [bins, bins, layers]).astype(int), 0, [bins - 1, bins - 1,
                                                                               layers - 1])
    flat = (idx[:, 0] * bins + idx[:, 1]) * layers + idx[:, 2]
    return np.bincount(flat, minlength=bins * bins * layers) / len(cloud)


def overlap_score(a: np.ndarray, b: np.ndarray, radius: float = 0.05) -> float:
    """Symmetric fraction of points with a neighbour in the other cloud within ``radius``."""
    da, _ = cKDTree(b).query(a)
    db, _ = cKDTree(a).query(b)
    return float(((da < radius).mean() + (db < radius).mean()) / 2)


def difficulty_report(root: PathLike, area: Area, max_pairs: int = 200, seed: int = 0) -> Dict:
    """AR@1 of the occupancy descriptor (with its per-query hit table, ``occupancy_hits``, for
    intervals), and mean overlap of same-place / 50 m-apart pairs."""
    db, q = build_evaluation_sets(root, area)
    cache: Dict[str, np.ndarray] = {}

    def cloud(entry):
        p = entry["query"]
        if p not in cache:
            cache[p] = read_submap(f"{root}/{p}", area.points_per_submap)
        return cache[p]
    dim = len(occupancy_descriptor(np.zeros((1, 3))))
    dd = [np.array([occupancy_descriptor(cloud(d[k])) for k in sorted(d)]).reshape(len(d), dim)
          for d in db]
    qd = [np.array([occupancy_descriptor(cloud(x[k])) for k in sorted(x)]).reshape(len(x), dim)
          for x in q]
    res = evaluate_descriptors(db, q, dd, qd)
    rng = np.random.default_rng(seed)
    same, far = [], []
    for j, qs in enumerate(q):
        for k in sorted(qs):
            e = qs[k]
            for i in range(len(db)):
                if i == j or not e.get(i) or len(same) >= max_pairs:
                    continue
                xy = np.array([[v["northing"], v["easting"]] for _, v in sorted(db[i].items())])
                dist = np.hypot(*(xy - [e["northing"], e["easting"]]).T)
                near = int(np.argmin(dist))
                away = np.nonzero(dist > 50)[0]
                if len(away) == 0:
                    continue
                same.append(overlap_score(cloud(e), cloud(db[i][near])))
                far.append(overlap_score(cloud(e), cloud(db[i][int(rng.choice(away))])))
    return {"occupancy_ar@1": res["ar@1"], "occupancy_ar@1%": res["ar@1%"],
            "occupancy_recall_at_n": res["recall_at_n"], "occupancy_hits": res["hits"],
            "same_place_overlap": float(np.mean(same)) if same else float("nan"),
            "far_overlap": float(np.mean(far)) if far else float("nan"), "pairs": len(same),
            "num_queries": res["num_queries"]}
