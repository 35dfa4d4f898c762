"""bf16 beside fp32 on trained weights: descriptor agreement and recall on one town.

Loads the town's trained model (the demo's ``train/model.pth``, or ``--model``), evaluates the
town's test protocol with ``precision="fp32"`` and ``"bf16"`` (the same ``embed_clouds`` path the
commands use), and prints AR@1 / AR@1% / R@5 of each, their paired difference with a 95 %
interval (same queries), the cosine of bf16 to fp32 descriptors over every evaluated submap, how
many queries change their top-1 match, and the time of each embedding pass.

Run: python benchmarks/precision.py [--town minkunext-demo] [--model PATH] [--json OUT]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from _common import machine_line  # noqa: E402


def _evaluated_clouds(root: Path, area) -> list:
    """Every submap the area's protocol evaluates, read once."""
    from minkunext.data.pnv import build_evaluation_sets, read_submaps
    db_sets, q_sets = build_evaluation_sets(root, area)
    paths = sorted({e["query"] for d in db_sets + q_sets for e in d.values()})
    return read_submaps([root / p for p in paths], area.points_per_submap, False)[0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--town", default="minkunext-demo", help="town folder (as the demo writes it)")
    ap.add_argument("--model", default=None, help="checkpoint (default: TOWN/train/model.pth)")
    ap.add_argument("--json", default=None, help="also write the figures here")
    args = ap.parse_args()

    from minkunext.data.pnv.areas import find_area
    from minkunext.embedding import resolve_precision
    from minkunext.evaluation.benchmark import evaluate_area
    from minkunext.evaluation.bootstrap import paired_difference
    from minkunext.models import load_pretrained
    from minkunext.runtime import tune_cpu_allocator

    town = Path(args.town)
    area = find_area(town)
    if area is None:
        raise SystemExit(f"--town: {town} has no synth/area.json (run `minkunext demo --out {town}`)")
    ckpt = Path(args.model) if args.model else town / "train" / "model.pth"
    if not ckpt.is_file():
        raise SystemExit(f"--model: {ckpt} does not exist (train first: `minkunext demo`)")
    resolve_precision("bf16", "cpu")  # refuses, naming the device, where bf16 does not run
    tune_cpu_allocator()
    model = load_pretrained(ckpt).eval()
    print(machine_line())
    print(f"model {ckpt}: {sum(p.numel() for p in model.parameters()):,} parameters; town {town}")

    # descriptors of every evaluated submap, twice in each precision (interleaved), timed
    from minkunext import embed_clouds
    clouds = _evaluated_clouds(town, area)
    times = {"fp32": [], "bf16": []}
    desc = {}
    for prec in ("fp32", "bf16", "fp32", "bf16"):
        t0 = time.perf_counter()
        desc[prec] = embed_clouds(model, clouds, batch_size=16, progress=False, precision=prec)
        times[prec].append(time.perf_counter() - t0)
    a, b = desc["fp32"], desc["bf16"]
    cos = (a * b).sum(1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
    n = len(a)
    t32, t16 = min(times["fp32"]), min(times["bf16"])
    print(f"{n} submaps: fp32 {t32:.2f} s, bf16 {t16:.2f} s ({t32 / t16:.2f}x); bf16 vs fp32 "
          f"cosine min {cos.min():.6f}, mean {cos.mean():.6f}")

    results = {prec: evaluate_area(model, town, area, progress=False, precision=prec)
               for prec in ("fp32", "bf16")}
    for prec, r in results.items():
        print(f"  {prec}: AR@1 {r['ar@1']:.2f}  AR@1% {r['ar@1%']:.2f}  R@5 {r['recall_at_n'][4]:.2f}"
              f"  ({len(r['hits']['rank'])} query-run pairs)")
    diff = paired_difference(results["bf16"], results["fp32"], names=("bf16", "fp32"))
    lo, hi = diff["ar@1_ci"]
    print(f"  bf16 - fp32: AR@1 {diff['ar@1']:+.2f} [{lo:+.2f}, {hi:+.2f}] (paired, same queries)")
    t32_, t16_ = (np.asarray(results[p]["hits"]["top1"]) for p in ("fp32", "bf16"))
    changed = int((t32_ != t16_).sum())
    print(f"  (query, run pair) entries whose top-1 match differs: {changed} of {len(t32_)}")
    if args.json:
        out = {"submaps": n, "fp32_s": t32, "bf16_s": t16, "cosine_min": float(cos.min()),
               "cosine_mean": float(cos.mean()),
               "ar@1": {p: float(r["ar@1"]) for p, r in results.items()},
               "ar@1_diff": float(diff["ar@1"]), "ar@1_diff_ci": [float(lo), float(hi)],
               "entries_changed": changed, "entries": len(t32_)}
        Path(args.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    with torch.no_grad():
        main()
