"""The ``minkunext`` command."""
from __future__ import annotations

import argparse
import sys
from typing import List, Optional


def _cmd_models(args: argparse.Namespace) -> int:
    from .models import create_model, list_models, model_entry
    for name in list_models():
        e = model_entry(name)
        n = sum(p.numel() for p in create_model(name).parameters())
        ar = f"{e.oxford_ar1:.1f}" if e.oxford_ar1 is not None else "-"
        print(f"{name:28s} {n / 1e6:8.2f} M  paper Oxford AR@1 {ar:>5s}  {e.description}")
    return 0


def _cmd_embed_smoke(args: argparse.Namespace) -> int:
    import torch

    from .data.toy import street_batch
    from .embedding import embed_clouds
    from .models import create_model
    torch.manual_seed(0)
    model = create_model(args.model)
    clouds = street_batch(args.clouds, 4096, seed=0)
    desc = embed_clouds(model, clouds, batch_size=args.clouds)
    print(f"{args.model} (untrained weights): {len(clouds)} generated clouds -> descriptors "
          f"{desc.shape}, first values {desc[0, :4].round(4).tolist()}")
    return 0


def _load_model(args: argparse.Namespace):
    import torch

    from .models import create_model, load_pretrained
    if args.checkpoint:
        model = load_pretrained(args.checkpoint, name=args.model if args.model_given else None)
        trained = True
    else:
        torch.manual_seed(0)
        model = create_model(args.model)
        trained = False
    return model, trained


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from .evaluation.benchmark import evaluate
    from .evaluation.report import results_markdown, write_results
    args.model_given = args.model is not None
    args.model = args.model or "minkunext"
    model, trained = _load_model(args)
    if not trained:
        print(f"note: no --checkpoint given: {args.model} has untrained (random) weights")
    results = evaluate(model, args.root, areas=args.areas, batch_size=args.batch_size,
                       device=args.device, skip_bad=args.skip_bad)
    label = args.checkpoint or f"{args.model} (untrained)"
    print(results_markdown(results, label=label))
    for area, r in results.items():
        if r.get("skipped"):
            print(f"{area}: skipped {len(r['skipped'])} bad file(s):")
            for s in r["skipped"]:
                print(f"  {s}")
    if args.out:
        files = write_results(results, args.out, label=label)
        print("wrote " + ", ".join(str(p) for p in files.values()))
    return 0


def _cmd_eval_sets(args: argparse.Namespace) -> int:
    from .data.pnv import build_evaluation_sets, save_evaluation_sets
    for area in args.areas:
        db, q = build_evaluation_sets(args.root, area)
        paths = save_evaluation_sets(db, q, args.out, area)
        print(f"{area}: {len(db)} runs, {sum(map(len, db))} database submaps, "
              f"{sum(map(len, q))} queries -> {paths[0]}, {paths[1]}")
    return 0


def _cmd_tuples(args: argparse.Namespace) -> int:
    from .data.pnv import build_training_tuples, export_pointnetvlad_pickle
    ts = build_training_tuples(args.root, args.protocol)
    ts.save(args.out)
    npos = sum(len(ts.positives(i)) for i in range(len(ts)))
    print(f"{args.protocol}: {len(ts)} training submaps, {npos} positive pairs -> {args.out}")
    if args.pickle:
        export_pointnetvlad_pickle(ts, args.pickle)
        print(f"also wrote PointNetVLAD pickle {args.pickle}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="minkunext", description=__doc__)
    sub = ap.add_subparsers(dest="command", required=True)
    p = sub.add_parser("models", help="list the registered models with their sizes")
    p.set_defaults(func=_cmd_models)
    p = sub.add_parser("smoke", help="embed generated clouds with an untrained model")
    p.add_argument("--model", default="minkunext")
    p.add_argument("--clouds", type=int, default=4)
    p.set_defaults(func=_cmd_embed_smoke)
    areas = ["oxford", "university", "residential", "business"]
    p = sub.add_parser("evaluate", help="recall table of a model on a PointNetVLAD-layout folder")
    p.add_argument("--root", required=True, help="benchmark root (holds oxford/, inhouse_datasets/)")
    p.add_argument("--areas", nargs="+", default=areas, choices=areas)
    p.add_argument("--checkpoint", help="authors' .pth or a minkunext checkpoint")
    p.add_argument("--model", default=None, help="registered model name (default minkunext)")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--device", default=None)
    p.add_argument("--skip-bad", action="store_true", help="skip unreadable submaps, list them")
    p.add_argument("--out", help="folder for results.md, results.json, recall.png")
    p.set_defaults(func=_cmd_evaluate)
    p = sub.add_parser("eval-sets", help="write the evaluation pickles of areas")
    p.add_argument("--root", required=True)
    p.add_argument("--areas", nargs="+", default=areas, choices=areas)
    p.add_argument("--out", required=True)
    p.set_defaults(func=_cmd_eval_sets)
    p = sub.add_parser("tuples", help="training tuples of a protocol (npz; optional pickle)")
    p.add_argument("--root", required=True)
    p.add_argument("--protocol", default="baseline", choices=["baseline", "refined"])
    p.add_argument("--out", required=True, help="output .npz")
    p.add_argument("--pickle", help="also export PointNetVLAD's dict-of-dicts pickle here")
    p.set_defaults(func=_cmd_tuples)
    return ap


def main(argv: Optional[List[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError) as e:
        print(f"minkunext {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
