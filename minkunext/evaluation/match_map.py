"""Top-down map of an evaluation: every run's positions, and each query's top-1 match drawn from
the query to the matched database submap, green where it is a true neighbour, red where not."""
from __future__ import annotations

import io
from typing import Dict, List, Sequence

import numpy as np

from ..atomic import atomic_write_bytes


def match_segments(database_sets: Sequence[Dict[int, dict]], query_sets: Sequence[Dict[int, dict]],
                   hits: dict) -> Dict[str, np.ndarray]:
    """Per evaluated (query, database run) pair: ``query`` [M, 2] and ``match`` [M, 2] positions
    (northing, easting) of the query and of its top-1 database submap, and ``correct`` [M]
    (the top-1 is a true neighbour)."""
    if "top1" not in hits:
        raise ValueError("hits: no top-1 matches (results computed before they were recorded)")
    where: Dict[str, tuple] = {}
    for j, qs in enumerate(query_sets):
        for key, e in qs.items():
            where[str(e.get("query", f"{j}/{key}"))] = (j, key)
    db_keys = [sorted(d) for d in database_sets]
    q_xy, m_xy, ok = [], [], []
    for qi, pi, top1, rank in zip(hits["query"], hits["pair"], hits["top1"], hits["rank"]):
        i, j = hits["pairs"][pi]
        name = hits["queries"][qi]
        if name not in where:
            raise ValueError(f"hits: query {name!r} is not in the query sets")
        jj, key = where[name]
        q = query_sets[jj][key]
        if not 0 <= top1 < len(db_keys[i]):
            raise ValueError(f"hits: top-1 index {top1} outside database run {i} "
                             f"({len(db_keys[i])} submaps)")
        m = database_sets[i][db_keys[i][top1]]
        q_xy.append((q["northing"], q["easting"]))
        m_xy.append((m["northing"], m["easting"]))
        ok.append(db_keys[i][top1] in set(q.get(i, [])))
    return {"query": np.asarray(q_xy, float).reshape(-1, 2),
            "match": np.asarray(m_xy, float).reshape(-1, 2), "correct": np.asarray(ok, bool)}


def plot_match_map(database_sets: Sequence[Dict[int, dict]], query_sets: Sequence[Dict[int, dict]],
                   hits: dict, path, title: str = "") -> Dict[str, int]:
    """PNG (written atomically) of the runs seen from above with each query's top-1 match;
    returns the counts of correct and wrong matches drawn."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection
    seg = match_segments(database_sets, query_sets, hits)
    fig, ax = plt.subplots(figsize=(7, 7), dpi=100)
    for i, d in enumerate(database_sets):
        xy = np.array([(e["easting"], e["northing"]) for e in d.values()]).reshape(-1, 2)
        ax.scatter(xy[:, 0], xy[:, 1], s=4, color="0.75", label="database submaps" if i == 0 else None)
    lines: List[np.ndarray] = [np.stack([q[::-1], m[::-1]]) for q, m in zip(seg["query"], seg["match"])]
    colours = np.where(seg["correct"][:, None], [[0.1, 0.6, 0.1, 0.8]], [[0.85, 0.1, 0.1, 0.6]])
    if lines:
        ax.add_collection(LineCollection(lines, colors=colours, linewidths=0.8))
        ax.scatter(seg["query"][:, 1], seg["query"][:, 0], s=10, c=colours, zorder=3)
    n_ok, n_bad = int(seg["correct"].sum()), int((~seg["correct"]).sum())
    ax.plot([], [], color="green", label=f"top-1 correct ({n_ok})")
    ax.plot([], [], color="red", label=f"top-1 wrong ({n_bad}): line to the match")
    ax.set_aspect("equal")
    ax.set_xlabel("easting (m)")
    ax.set_ylabel("northing (m)")
    ax.set_title(title or "top-1 matches")
    ax.legend(loc="best", fontsize=8)
    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return {"correct": n_ok, "wrong": n_bad}
