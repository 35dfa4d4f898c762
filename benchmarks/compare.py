"""MinkUNeXt vs MinkLoc3Dv2 vs training-free baselines on one synthetic town, same training
budget, same protocol: AR@1 / AR@1% with 95 % intervals, paired differences, parameters and
inference time per cloud (beside the machine's dense GEMM rate measured in the same run).

The learned models train with the `demo` recipe (same epochs, batch, lr schedule, time budget,
seed); MinkUNeXt at the demo preset's quarter width, MinkLoc3Dv2 at its released size (the two
have about the same number of parameters). A model already trained in the folder with the same
config is reused (the demo's own `train/` for MinkUNeXt).

Run: python benchmarks/compare.py [--town minkunext-demo] [--preset demo] [--seed 0]
     [--config demo] [--set key=value ...] [--protocol same-sensor|cross-sensor|...]
     -> TOWN/compare[-PROTOCOL]/results.{md,json}, recall.png
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys

import torch

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from _common import open_town, timeit  # noqa: E402

LEARNED = {  # name -> (registry model, model_options, training folder under the town)
    "MinkUNeXt": ("minkunext", None, "train"),  # None: the config's own options
    "MinkLoc3Dv2": ("minkloc3dv2", {"init": "kaiming"}, "train-minkloc3dv2"),
}


def _ms_per_cloud(model, clouds, repeat: int = 3) -> float:
    from minkunext import embed_clouds
    return timeit(lambda: embed_clouds(model, clouds, batch_size=16), repeat=repeat) \
        / len(clouds) * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--town", default="minkunext-demo", help="town folder (generated if missing)")
    ap.add_argument("--preset", default="demo", help="town preset")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--config", default="demo", help="training preset or YAML (both models)")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE")
    ap.add_argument("--models", nargs="+", default=list(LEARNED), choices=list(LEARNED))
    ap.add_argument("--set-minkloc3dv2", nargs="*", default=[], metavar="KEY=VALUE",
                    help="overrides for MinkLoc3Dv2's config only (e.g. lr=0.0001)")
    ap.add_argument("--init", default="kaiming", choices=["kaiming", "released"],
                    help="MinkLoc3Dv2's initialisation (MinkUNeXt follows the config)")
    ap.add_argument("--protocol", help="a sensor protocol of a town recording a sensor per run "
                    "(same-sensor, cross-sensor, ...: minkunext.data.pnv.sensors)")
    args = ap.parse_args()

    from minkunext.data.pnv import read_submap
    from minkunext.data.pnv.tuples import sensor_protocol
    from minkunext.data.pnv.tuples import area_training_tuples
    from minkunext.demo import train_or_reuse
    from minkunext.evaluation.benchmark import evaluate_area
    from minkunext.evaluation.difficulty import difficulty_report
    from minkunext.evaluation.report import write_methods
    from minkunext.models import create_model, load_pretrained
    from minkunext.training.config import config_to_dict, load_config
    town, area = open_town(args.town, args.preset, args.seed)
    suffix = ""
    if args.protocol:
        ts, area = sensor_protocol(town, area, args.protocol)
        suffix = f"-{args.protocol}"
        print(f"protocol {args.protocol}: {len(ts)} training submaps, evaluated on {area.name}")
    else:
        ts = area_training_tuples(town, area)
    base = load_config(args.config, args.set)
    sample = sorted((town / area.folder).rglob("*.bin"))[:64]
    clouds = [read_submap(p, area.points_per_submap) for p in sample]
    methods, meta = {}, {}
    for name in args.models:
        model_name, options, folder = LEARNED[name]
        own = base
        if options is not None:
            options = dict(options, init=args.init)
            if args.init != "kaiming":
                folder += f"-{args.init}"
            if args.set_minkloc3dv2:
                own = load_config(args.config, list(args.set) + list(args.set_minkloc3dv2))
                folder += "-" + "-".join(x.replace("=", "") for x in args.set_minkloc3dv2)
        cfg = dataclasses.replace(own, model=model_name,
                                  model_options=base.model_options if options is None else options)
        ckpt, history, interrupted = train_or_reuse(town, town / (folder + suffix), cfg,
                                                    args.config, ts, area)
        if interrupted:
            print("interrupted; run again to continue")
            return
        model = load_pretrained(ckpt)
        r = evaluate_area(model, town, area, batch_size=16, progress=False)
        label = f"{name} ({args.config} recipe" + "".join(
            f", {x}" for x in (args.set_minkloc3dv2 if options is not None else [])) + ")"
        methods[label] = {k: r[k] for k in ("ar@1", "ar@1%", "recall_at_n", "hits")}
        meta[label] = {"parameters": sum(p.numel() for p in model.parameters()),
                       "ms_per_cloud": _ms_per_cloud(model, clouds),
                       "config": config_to_dict(cfg),
                       "training_s": history[-1].get("elapsed_s") if history else None,
                       "epochs": len(history)}
    sc = create_model("scan_context")
    r = evaluate_area(sc, town, area, batch_size=16, progress=False)
    methods["Scan Context (training-free)"] = {k: r[k] for k in ("ar@1", "ar@1%", "recall_at_n",
                                                                 "hits")}
    meta["Scan Context (training-free)"] = {"parameters": 0, "ms_per_cloud": _ms_per_cloud(sc, clouds)}
    diff = difficulty_report(town, area)
    methods["occupancy grid (training-free)"] = {
        "ar@1": diff["occupancy_ar@1"], "ar@1%": diff["occupancy_ar@1%"],
        "recall_at_n": diff["occupancy_recall_at_n"], "hits": diff["occupancy_hits"]}
    tag = suffix + (f"-init-{args.init}" if args.init != "kaiming" else "") + "".join(
        f"-{x.replace('=', '')}" for x in args.set_minkloc3dv2)
    files = write_methods(methods, town / f"compare{tag}", area.name, extra={"models": meta,
                                                                       "training_submaps": len(ts)})
    res = json.loads(files["json"].read_text())
    print(f"\n| method ({area.name}) | AR@1 | AR@1% | parameters | ms / cloud |")
    print("| --- | --- | --- | --- | --- |")
    for name, m in res["methods"].items():
        ci = m.get("ar@1_ci")
        ci1 = m.get("ar@1%_ci")
        extra = meta.get(name, {})
        params = f"{extra['parameters'] / 1e6:.2f} M" if "parameters" in extra else "-"
        ms = f"{extra['ms_per_cloud']:.1f}" if "ms_per_cloud" in extra else "-"
        print(f"| {name} | {m['ar@1']:.1f} [{ci[0]:.1f}, {ci[1]:.1f}] | {m['ar@1%']:.1f} "
              f"[{ci1[0]:.1f}, {ci1[1]:.1f}] | {params} | {ms} |")
    print()
    for p in res.get("paired", []):
        lo, hi = p["ar@1_ci"]
        print(f"{p['a']} - {p['b']}: AR@1 {p['ar@1']:+.1f} [{lo:+.1f}, {hi:+.1f}]")
    print("wrote " + ", ".join(str(p) for p in files.values()))


if __name__ == "__main__":
    torch.manual_seed(0)
    main()
