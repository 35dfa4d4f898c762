"""Learning curve on a synthetic town: AR@1 / AR@1% with 95 % intervals after each of a list of
epoch budgets, one training run per model continued from budget to budget, evaluated on the
town's (or the protocol's) test runs. Training never validates on the test runs (val_every=0).

The learning-rate schedule is the config's and does not change between budgets (a resumed run
keeps its milestones): give ``--set milestones=[N]`` beyond the last budget for a constant rate.
Every point is written as soon as it is evaluated; stop any time (Ctrl-C) and run the same
command again to go on (trained epochs and evaluated points are kept).

Run: python benchmarks/learning_curve.py --town BENCH [--preset bench] [--protocol same-sensor]
     [--models MinkUNeXt MinkLoc3Dv2] [--epochs 2 6 12 24] [--config demo] [--set k=v ...]
     [--set-minkloc3dv2 k=v ...] [--train-submaps N] [--name NAME]
     -> TOWN/NAME (default curve[-PROTOCOL])/results.{md,json}, curve.png, one training
        folder per model
"""
from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from _common import (machine_line, open_protocol, town_parser,  # noqa: E402
                     train_and_evaluate)
from compare import LEARNED  # noqa: E402


def _label(model: str, epochs: int) -> str:
    return f"{model}, {epochs} epochs"


def _plot(points, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 4))
    for model in dict.fromkeys(p["model"] for p in points):
        mine = sorted((p for p in points if p["model"] == model), key=lambda p: p["epochs"])
        x = [p["epochs"] for p in mine]
        ax.plot(x, [p["ar@1"] for p in mine], marker="o", label=model)
        ax.fill_between(x, [p["ar@1_ci"][0] for p in mine], [p["ar@1_ci"][1] for p in mine],
                        alpha=0.2)
    ax.set_xlabel("training epochs")
    ax.set_ylabel("AR@1 (%)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    ap = town_parser(__doc__)
    ap.add_argument("--models", nargs="+", default=list(LEARNED), choices=list(LEARNED))
    ap.add_argument("--epochs", nargs="+", type=int, default=[2, 6, 12, 24])
    ap.add_argument("--config", default="demo", help="training preset or YAML (every model)")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE")
    ap.add_argument("--set-minkloc3dv2", nargs="*", default=[], metavar="KEY=VALUE")
    ap.add_argument("--train-submaps", type=int, metavar="N",
                    help="train on N of the training submaps (a seeded random choice, the same "
                    "for every call): a size-matched control of a smaller training set")
    ap.add_argument("--name", help="output folder under the town")
    args = ap.parse_args()
    if any(e < 1 for e in args.epochs):
        ap.error("--epochs: every budget must be >= 1")
    if args.train_submaps is not None and args.train_submaps < 2:
        ap.error("--train-submaps: expected at least 2")

    from minkunext.atomic import atomic_write_bytes
    from minkunext.evaluation.difficulty import difficulty_report
    from minkunext.evaluation.report import write_methods
    from minkunext.training.config import config_to_dict, load_config

    town, ts, area, val = open_protocol(args.town, args.preset, args.seed, args.protocol,
                                         args.holdout, args.holdout_database)
    all_submaps = len(ts)
    if args.train_submaps is not None:
        if args.train_submaps > len(ts):
            ap.error(f"--train-submaps: {args.train_submaps} asked, the training set has "
                     f"{len(ts)}")
        keep = np.random.default_rng(0).choice(len(ts), args.train_submaps, replace=False)
        ts = ts.subset(np.sort(keep))
    out = town / (args.name or ("curve" + (f"-{args.protocol}" if args.protocol else "")))
    out.mkdir(parents=True, exist_ok=True)
    state_file = out / "points.json"
    points = json.loads(state_file.read_text()) if state_file.is_file() else []
    before = json.loads((out / "results.json").read_text()) \
        if (out / "results.json").is_file() else {}
    methods = before.get("methods", {})
    had = before.get("training_submaps")
    if had is not None and had != len(ts):
        ap.error(f"{out}: its runs trained on {had} submaps, this call on {len(ts)} "
                 "(--train-submaps); choose another --name")
    print(f"{len(ts)} training submaps (of {all_submaps}), evaluated on {area.name}; budgets "
          f"{args.epochs} epochs")
    base_sets = ["val_every=0", "time_budget_s=null"] + list(args.set)
    configs = {}  # each model's config (a budget changes only its epochs)
    for name in args.models:
        model_name, options, _ = LEARNED[name]
        own = load_config(args.config, base_sets + (list(args.set_minkloc3dv2)
                                                    if options is not None else []))
        configs[name] = dataclasses.replace(own, model=model_name, model_options=(
            own.model_options if options is None else options))
    budgets = sorted(set(args.epochs))
    extra = {"training_submaps": len(ts), "of_training_submaps": all_submaps,
             "machine": machine_line(), "budgets": budgets, "holdout": args.holdout,
             "holdout_database": args.holdout_database,
             "configs": {n: config_to_dict(dataclasses.replace(c, epochs=budgets[-1]))
                         for n, c in configs.items()}}
    for budget in budgets:  # every model at a budget before the next budget
        for name in args.models:
            if any(p["model"] == name and p["epochs"] == budget for p in points):
                continue
            cfg = dataclasses.replace(configs[name], epochs=budget)
            run_dir = out / f"train-{name}"
            t0 = time.perf_counter()
            summary, r = train_and_evaluate(cfg, ts, town, area, run_dir, val)
            if r is None:
                return
            label = _label(name, budget)
            methods[label] = {k: r[k] for k in ("ar@1", "ar@1%", "recall_at_n", "hits")}
            files = write_methods(methods, out, area.name, extra=extra)
            got = json.loads(files["json"].read_text())["methods"][label]
            points.append({"model": name, "epochs": budget, "training_s": summary["elapsed_s"],
                           "this_call_s": time.perf_counter() - t0, "ar@1": got["ar@1"],
                           "ar@1_ci": got["ar@1_ci"], "ar@1%": got["ar@1%"],
                           "ar@1%_ci": got["ar@1%_ci"],
                           "lr_drops_after": [h["epoch"] for h in summary["history"]
                                              if "lr_drop_to" in h]})
            atomic_write_bytes(state_file, json.dumps(points, indent=1).encode())
            _plot(points, out / "curve.png")
            print(f"{label}: AR@1 {got['ar@1']:.1f} [{got['ar@1_ci'][0]:.1f}, "
                  f"{got['ar@1_ci'][1]:.1f}], AR@1% {got['ar@1%']:.1f}, trained "
                  f"{summary['elapsed_s'] / 60:.1f} min", flush=True)
    if "occupancy grid (training-free)" not in methods:
        diff = difficulty_report(town, area)
        methods["occupancy grid (training-free)"] = {
            "ar@1": diff["occupancy_ar@1"], "ar@1%": diff["occupancy_ar@1%"],
            "recall_at_n": diff["occupancy_recall_at_n"], "hits": diff["occupancy_hits"]}
        write_methods(methods, out, area.name, extra=extra)
    res = json.loads((out / "results.json").read_text())
    print("\n| model | epochs | training min | AR@1 | AR@1% |\n| --- | --- | --- | --- | --- |")
    for p in sorted(points, key=lambda p: (p["model"], p["epochs"])):
        print(f"| {p['model']} | {p['epochs']} | {p['training_s'] / 60:.1f} | {p['ar@1']:.1f} "
              f"[{p['ar@1_ci'][0]:.1f}, {p['ar@1_ci'][1]:.1f}] | {p['ar@1%']:.1f} |")
    for p in res.get("paired", []):
        a, b = p["a"].split(", "), p["b"].split(", ")
        if a[-1] == b[-1] and a[0] != b[0]:  # two models at the same budget
            lo, hi = p["ar@1_ci"]
            print(f"{p['a']} - {p['b']}: AR@1 {p['ar@1']:+.1f} [{lo:+.1f}, {hi:+.1f}]")
    print(f"wrote {out / 'results.md'}, {out / 'curve.png'}")


if __name__ == "__main__":
    torch.manual_seed(0)
    main()
