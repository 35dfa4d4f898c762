"""``minkunext demo``: the main job, synthetic town -> train -> recall table."""
from __future__ import annotations

import argparse

from . import _args
from .checks import non_negative_int


def run(args: argparse.Namespace) -> int:
    from ..demo import run_demo
    r = run_demo(args.out, preset=args.preset, seed=args.seed, config=args.config,
                 overrides=args.set or [], overwrite=args.overwrite,
                 argv=getattr(args, "argv", None), workers=None)
    return 130 if r["status"] == "interrupted" else 0


def register(sub) -> None:
    from ..data.synth.presets import PRESETS
    p = sub.add_parser("demo", help="the main job: synthetic town -> train -> recall table")
    p.add_argument("--out", default="minkunext-demo", help="output folder")
    p.add_argument("--overwrite", action="store_true",
                   help="regenerate a town / retrain a model of another preset, seed or config "
                   "found in --out (refused without it; the same ones are reused)")
    p.add_argument("--preset", default="demo", choices=list(PRESETS),
                   help="synthetic town preset")
    p.add_argument("--seed", type=non_negative_int, default=0,
                   help="another seed gives another town")
    p.add_argument("--config", default="demo", help="training preset or YAML file")
    _args.overrides_arg(p, "override training config keys")
    p.set_defaults(func=run)
