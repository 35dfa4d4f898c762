"""Localisation in large maps: IVF-PQ with exact re-ranking of the top R candidates (on the map's
stored float descriptors) vs exact search, and the split of one ``localize`` query (preprocessing,
embedding, search) against a 10,000-submap map.

Part 1 (``--n``, default 1 M): route-like descriptors (random walks, see retrieval.py), queries =
perturbed map entries; recall@1 vs exact = how often the top-1 equals exact search's top-1;
query time per query, one query at a time (as ``localize`` does).
Part 2 (``--map-size``, default 10,000): a map of the network's descriptor size; raw metric
scans (street with ground, 30 k points) through the default submap frame, the network
(``--split-model full`` as released or ``demo`` width; untrained weights: the time does not depend
on them), then flat and IVF-PQ (+ exact re-rank) search.

Run: python benchmarks/localize.py [--n 1000000] [--queries 200] [--map-size 10000]
     [--skip-large] [--skip-split] [--split-model full|demo] [--threads 2]
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import torch

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from _common import machine_line  # noqa: E402
from retrieval import make_routes  # noqa: E402

from minkunext.mapping import IndexOptions, PlaceMap  # noqa: E402


def synthetic_map(db: np.ndarray, index: IndexOptions, name: str = "synthetic") -> PlaceMap:
    meta = {"model": {"name": name}, "descriptor_dim": db.shape[1], "retrieval": {"kind": "l2"},
            "index": index.to_dict(), "frame": None, "submaps": None}
    return PlaceMap(db, np.zeros((len(db), 2)), [f"{i}.bin" for i in range(len(db))], meta)


def per_query(pm: PlaceMap, q: np.ndarray, k: int, rerank=None):
    """(indices [M, k], median seconds per query), one query at a time."""
    idx, times = [], []
    for row in q:
        t0 = time.perf_counter()
        _, i, _ = pm.search(row[None], k, rerank)
        times.append(time.perf_counter() - t0)
        idx.append(i[0])
    return np.array(idx), float(np.median(times))


def large(args) -> None:
    t0 = time.perf_counter()
    db, q = make_routes(args.n, args.dim, args.queries)
    print(f"route data: {args.n:,} x {args.dim} ({db.nbytes / 2**20:.0f} MB), {args.queries} "
          f"queries (made in {time.perf_counter() - t0:.1f} s)")
    flat = synthetic_map(db, IndexOptions())
    t0 = time.perf_counter()
    flat.index()
    exact, t_flat = per_query(flat, q, args.k)
    print(f"exact (flat): build {time.perf_counter() - t0 - t_flat * len(q):.1f} s, "
          f"{t_flat * 1e3:.2f} ms/query")
    ivf = synthetic_map(db, IndexOptions(kind="ivfpq", nprobe=args.nprobe))
    t0 = time.perf_counter()
    index = ivf.index()
    print(f"IVF-PQ: nlist {index.index.nlist}, m {index.index.pq.M}, nprobe {args.nprobe}: "
          f"built in {time.perf_counter() - t0:.1f} s, codes "
          f"{index.memory_bytes() / 2**20:.0f} MB (+ {db.nbytes / 2**20:.0f} MB float "
          "descriptors kept for re-ranking)")
    for r in args.rerank:
        got, t = per_query(ivf, q, args.k, rerank=r)
        r1 = float(np.mean(got[:, 0] == exact[:, 0]))
        print(f"  rerank {r:4d}: recall@1 vs exact {100 * r1:5.1f} %, {t * 1e3:.2f} ms/query")


def _raw_scan(rng: np.random.Generator) -> np.ndarray:
    """A metric street scan with ground: about 30 k points within 40 m."""
    from minkunext.data.toy import street_cloud
    parts = [street_cloud(rng, 12000) * np.array([20.0, 10.0, 5.0]) + [0, 0, 5.2]]
    g = rng.uniform(-40, 40, (18000, 2))
    parts.append(np.c_[g, rng.normal(0, 0.03, len(g))])
    return np.concatenate(parts)


def split(args) -> None:
    from minkunext.data.frame import SubmapFrame
    from minkunext.embedding import embed_clouds
    from minkunext.models import create_model
    from minkunext.training.config import PRESETS
    torch.manual_seed(0)
    options = {} if args.split_model == "full" else dict(PRESETS["demo"].model_options)
    model = create_model("minkunext", **options)
    dim = model.descriptor_dim
    db, _ = make_routes(args.map_size, dim, 1, seed=1)
    maps = {kind: synthetic_map(db, IndexOptions(kind=kind, nprobe=args.nprobe), "minkunext")
            for kind in ("flat", "ivfpq")}
    for pm in maps.values():
        pm.index()
    frame = SubmapFrame()
    rng = np.random.default_rng(0)
    rows = []
    for _ in range(args.split_queries):
        scan = _raw_scan(rng)
        t0 = time.perf_counter()
        sub = frame.apply(scan)
        t1 = time.perf_counter()
        d = embed_clouds(model, [sub], batch_size=1)
        t2 = time.perf_counter()
        maps["flat"].search(d, 5)
        t3 = time.perf_counter()
        maps["ivfpq"].search(d, 5)
        t4 = time.perf_counter()
        rows.append((t1 - t0, t2 - t1, t3 - t2, t4 - t3))
    med = np.median(np.array(rows[1:] or rows), axis=0)  # the first query warms up
    n = sum(p.numel() for p in model.parameters())
    print(f"localize split, {args.map_size:,}-submap map of {dim}-d descriptors, MinkUNeXt "
          f"{args.split_model} ({n / 1e6:.2f} M params), raw scans of {len(scan):,} points, "
          f"median of {max(len(rows) - 1, 1)}: preprocessing {med[0] * 1e3:.0f} ms, embedding "
          f"{med[1] * 1e3:.0f} ms, search flat {med[2] * 1e3:.1f} ms / IVF-PQ + re-rank 100 "
          f"{med[3] * 1e3:.1f} ms; total (flat) {(med[0] + med[1] + med[2]) * 1e3:.0f} ms")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--dim", type=int, default=512, help="MinkUNeXt's descriptor size")
    ap.add_argument("--queries", type=int, default=200)
    ap.add_argument("--k", type=int, default=5)
    ap.add_argument("--nprobe", type=int, default=16)
    ap.add_argument("--rerank", type=int, nargs="+", default=[0, 25, 100, 400])
    ap.add_argument("--map-size", type=int, default=10_000)
    ap.add_argument("--split-queries", type=int, default=6)
    ap.add_argument("--split-model", choices=["full", "demo"], default="full",
                    help="full: MinkUNeXt as released; demo: the demo preset's reduced width")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--skip-large", action="store_true")
    ap.add_argument("--skip-split", action="store_true")
    args = ap.parse_args()
    import faiss
    faiss.omp_set_num_threads(args.threads)
    torch.set_num_threads(args.threads)
    print(machine_line())
    if not args.skip_large:
        large(args)
    if not args.skip_split:
        split(args)


if __name__ == "__main__":
    main()
