"""``minkunext evaluate``: the recall table of a model on a PointNetVLAD-layout folder."""
from __future__ import annotations

import argparse

from . import _args
from ._common import load_model, setup_device
from .checks import positive_int


def run(args: argparse.Namespace) -> int:
    from ..evaluation.benchmark import evaluate
    from ..evaluation.bootstrap import check_bootstrap, with_intervals
    from ..evaluation.report import results_markdown, write_results
    check_bootstrap(args.bootstrap)
    areas = args.areas
    if args.sensor and args.by_sensor:
        raise ValueError("--by-sensor: evaluates every pair of sensors; give it or --sensor, "
                         "not both")
    if args.by_sensor:  # refused before the model loads
        from ..data.pnv.sensors import require_sensors
        for a in areas:
            require_sensors(a)
    if args.sensor:  # only the test runs of one sensor (refused where an area has none)
        from ..data.pnv import get_area
        from ..data.pnv.sensors import sensor_area
        areas = [sensor_area(get_area(a), args.sensor) for a in areas]
    from ..evaluation.provenance import method_provenance, provenance_markdown, run_provenance
    setup_device(args)
    model, ckpt = load_model(args)
    results = evaluate(model, args.root, areas=areas, batch_size=args.batch_size,
                       device=args.device, skip_bad=args.skip_bad, precision=args.precision,
                       by_sensor=args.by_sensor)
    results = with_intervals(results, args.bootstrap)
    made_by = method_provenance(model, checkpoint=ckpt)
    label = made_by["method"]  # e.g. "minkunext (model.pth)", "scan_context (training-free)"
    prov = run_provenance(results, {label: made_by}, getattr(args, "argv", None))
    print(provenance_markdown(prov))
    print(results_markdown(results, label=label))
    for area, r in results.items():
        if r.get("skipped"):
            print(f"{area}: skipped {len(r['skipped'])} bad file(s):")
            for s in r["skipped"]:
                print(f"  {s}")
    if args.out:
        files = write_results(results, args.out, label=label, bootstrap=args.bootstrap,
                              provenance=prov)
        print("wrote " + ", ".join(str(p) for p in files.values()))
    return 0


def register(sub) -> None:
    p = sub.add_parser("evaluate", help="recall table of a model on a PointNetVLAD-layout folder")
    _args.root_arg(p)
    _args.areas_arg(p, "area.json files of your own areas")
    _args.model_args(p)
    _args.batch_size_arg(p)
    _args.device_args(p)
    _args.skip_bad_arg(p, "skip unreadable submaps, list them")
    p.add_argument("--out", help="folder for results.md, results.json, recall.png")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the results already in --out (refused without it)")
    p.add_argument("--bootstrap", type=positive_int, default=1000, metavar="N",
                   help="resamples of the queries for the 95 %% intervals (default 1000)")
    _args.sensor_arg(p, "evaluate only the test runs of this sensor (areas recording a sensor "
                     "per run, e.g. the 'bench' town; cross-sensor: train --sensor pushbroom)")
    p.add_argument("--by-sensor", action="store_true",
                   help="one table row per (database sensor, query sensor) of each area's test "
                        "runs: how well one sensor's submaps retrieve another's")
    p.set_defaults(func=run)
