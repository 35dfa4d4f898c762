"""``minkunext train``: train a model (Truncated Smooth-AP, multistaged backprop)."""
from __future__ import annotations

import argparse

from . import _args


def training_data(args: argparse.Namespace):
    """(training set, validation [(root, Area)]) from --tuples, --areas or --protocol."""
    from ..data.pnv import PROTOCOLS, build_training_tuples, get_area, import_training_pickle
    from ..data.pnv.tuples import TrainingSet, area_training_tuples, concat_training_sets
    if args.sensor and (args.tuples or not args.areas):
        raise ValueError("--sensor: selects the runs of --areas (not of --tuples or --protocol)")
    holdout = getattr(args, "holdout", None)
    if holdout is not None and (args.tuples or not args.areas):
        raise ValueError("--holdout: holds a validation split out of the training parts of "
                         "--areas (not of --tuples or --protocol)")
    if args.tuples:
        ts = (TrainingSet.load(args.tuples) if args.tuples.endswith(".npz")
              else import_training_pickle(args.tuples))
        names = args.areas or []
    elif args.areas and holdout is not None:
        from ..data.pnv.holdout import holdout_split
        splits = [holdout_split(args.root, get_area(a), holdout, sensor=args.sensor,
                                database=args.holdout_database) for a in args.areas]
        ts = concat_training_sets([t for t, _ in splits])
        if args.no_val:
            raise ValueError("--holdout: its split is for validation; drop --no-val")
        return ts, [(args.root, v) for _, v in splits] + [
            (args.root, get_area(a)) for a in (args.val_areas or [])]
    elif args.areas:
        areas = [get_area(a) for a in args.areas]
        ts = concat_training_sets([area_training_tuples(args.root, a, sensor=args.sensor)
                                   for a in areas])
        names = areas
        if args.sensor:  # validate on the test runs of the training sensor
            from ..data.pnv.sensors import sensor_area
            names = [sensor_area(a, args.sensor) for a in areas]
    else:
        ts = build_training_tuples(args.root, args.protocol)
        names = [n for n in PROTOCOLS[args.protocol]]
    val = [] if args.no_val else [(args.root, get_area(a)) for a in (args.val_areas or names)]
    return ts, val


def training_protocol(args: argparse.Namespace) -> str:
    """The name of the training data recorded in the model's contract."""
    from pathlib import Path
    if args.tuples:
        return f"tuples {Path(args.tuples).name}"
    if args.areas:
        names = [Path(a).parent.name if a.endswith(".json") else a for a in args.areas]
        return "areas " + ",".join(names) + (f" ({args.sensor})" if args.sensor else "") + (
            f", holdout {args.holdout:g}" if getattr(args, "holdout", None) else "")
    return args.protocol


def print_keys() -> None:
    """Every training config key with its type, default, range and meaning; the presets."""
    from ..training.config import PRESETS, config_keys
    keys = config_keys()
    w = [max(len(k.key) for k in keys), max(len(k.type) for k in keys),
         max(len(repr(k.default)) for k in keys)]
    print(f"{'key':{w[0]}s}  {'type':{w[1]}s}  {'default':{w[2]}s}  range: meaning")
    for k in keys:
        rng = f"{k.constraint}: " if k.constraint else ""
        print(f"{k.key:{w[0]}s}  {k.type:{w[1]}s}  {k.default!r:{w[2]}s}  {rng}{k.help}")
    print(f"presets (--config NAME): {', '.join(PRESETS)}; or a YAML file of these keys")


class _ListKeys(argparse.Action):
    """``--list-keys``: print the keys and exit (like --help, whatever else is given)."""

    def __init__(self, option_strings, dest, help=None):
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        print_keys()
        parser.exit(0)


def run(args: argparse.Namespace) -> int:
    from ..training.config import load_config
    from ..training.distributed import init_from_env, local_device
    from ..training.trainer import Trainer, resume_config
    if args.resume:  # the run's own config.yaml; --config / --set only where they agree
        cfg = resume_config(args.out, args.config, args.set or [])
    else:
        cfg = load_config(args.config or "baseline", args.set or [])
    dist = init_from_env(local_device(cfg.device))
    ts, val = training_data(args)
    usable = sum(len(ts.positives(i)) > 0 for i in range(len(ts)))
    if dist.is_main:
        print(f"training {cfg.model} on {len(ts)} submaps ({usable} with a positive) for "
              f"{cfg.epochs} epochs, batch {cfg.batch_size} in chunks of {cfg.batch_split_size}"
              + (f", {dist.world_size} processes" if dist.enabled else "")
              + (f", amp {cfg.amp}" if cfg.amp else "") + f" -> {args.out}")
    trainer = Trainer(cfg, ts, args.root, args.out, val_areas=val, dist=dist,
                      protocol=training_protocol(args))
    if dist.is_main:
        import torch

        from ..sparse.backends import describe
        from ..training.trainer import AMP_DTYPES
        print(f"sparse backend {describe(trainer.device, AMP_DTYPES[trainer.amp] or torch.float32)}")
    summary = trainer.fit(resume=args.resume, overwrite=getattr(args, "overwrite", False))
    if not dist.is_main:
        return 0
    print(f"{summary['status']}: {summary['epochs']} epochs, {summary['steps']} steps in "
          f"{summary['elapsed_s']:.0f} s")
    if "model" in summary:
        print(f"final model {summary['model']} (minkunext evaluate --checkpoint {summary['model']})")
        return 0
    print(f"resumable checkpoint {summary['last']} (run again with --resume)")
    return 130 if summary["status"] == "interrupted" else 0


def register(sub) -> None:
    from ..data.pnv.protocols import PROTOCOLS
    from ..choices import HOLDOUT_DATABASES, TRAIN_PRESETS
    p = sub.add_parser("train", help="train a model (Truncated Smooth-AP, multistaged backprop)")
    p.add_argument("--list-keys", action=_ListKeys,
                   help="print every config key with its type, default and range, and exit")
    p.add_argument("--config", default=None,
                   help=f"preset ({', '.join(TRAIN_PRESETS)}) or a YAML file (default baseline; "
                   "with --resume: the run's OUT/config.yaml)")
    _args.root_arg(p, "benchmark root holding the training submaps")
    p.add_argument("--areas", nargs="+",
                   help="train on these areas' training parts (names or area.json files)")
    p.add_argument("--protocol", default="baseline", choices=list(PROTOCOLS),
                   help="without --areas: the paper's training set of this protocol")
    p.add_argument("--tuples", help="a training-tuple .npz or a released training pickle")
    p.add_argument("--val-areas", nargs="+", help="validate on these areas (default: the "
                   "training areas that have test sets)")
    p.add_argument("--no-val", action="store_true", help="no validation")
    p.add_argument("--holdout", type=float, metavar="FRACTION",
                   help="with --areas: hold rectangles with this fraction of each area's training "
                   "submaps out of training and validate on them instead of the test runs (with "
                   "--val-areas: on those too); the plateau_* keys read this validation")
    p.add_argument("--holdout-database", choices=HOLDOUT_DATABASES, default="near",
                   help="with --holdout: validate against the training submaps near the held-out "
                   "rectangles (default) or all of them (harder: the test database spans the "
                   "whole area; slower)")
    _args.sensor_arg(p, "with --areas: train on the runs of this sensor only (validation on "
                     "its test runs)")
    _args.overrides_arg(p, "override config keys, e.g. lr=0.002 augmentation.erase_p=0.2")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pth with "
                   "OUT/config.yaml (--config / --set may change only epochs, val_every, "
                   "time_budget_s and other keys that do not alter the weights, and "
                   "milestones after the epochs trained)")
    p.add_argument("--overwrite", action="store_true",
                   help="start over in an OUT that holds a run (its model.pth / last.pth are "
                   "replaced); without it, or --resume, such an OUT is refused")
    p.add_argument("--out", default="minkunext-train", help="output folder")
    p.set_defaults(func=run)
