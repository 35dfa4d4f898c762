"""``minkunext synth``: generate a synthetic multi-run town benchmark."""
from __future__ import annotations

import argparse

from . import _args
from .checks import non_negative_int, positive_float, positive_int


def run(args: argparse.Namespace) -> int:
    from ..data.synth.generate import generate_town, synth_stats_line
    overrides = {"sensor": args.sensor} if args.sensor else {}
    if args.runs is not None:
        overrides["runs"] = args.runs
    if args.scale is not None:
        from ._common import scale_arg
        overrides["frame_scale"] = scale_arg(args.scale)
    if args.train_spacing is not None:
        overrides["train_spacing"] = args.train_spacing
    st = generate_town(args.out, args.preset, seed=args.seed, rebuild=args.rebuild,
                      workers=args.workers, **overrides)
    print(synth_stats_line(st))
    if st.get("rebuilt"):
        print(f"rebuilt {st['rebuilt']} submap file(s) that differed from what was written")
    print(f"area definition: {args.out}/{st['area'].folder}/area.json")
    return 0


def register(sub) -> None:
    from ..data.synth.presets import PRESETS
    p = sub.add_parser("synth", help="generate a synthetic multi-run town benchmark")
    p.add_argument("--out", required=True, help="benchmark root to write the town into")
    p.add_argument("--rebuild", action="store_true",
                   help="rebuild a town of another configuration in --out (refused without it; "
                   "the same configuration resumes)")
    p.add_argument("--preset", default="demo", choices=list(PRESETS), help="town preset")
    _args.sensor_arg(p, "sensor of every run (default: the preset's)")
    p.add_argument("--runs", type=positive_int, help="number of runs (default: the preset's)")
    p.add_argument("--scale", help="the submaps' frame: metres mapped to 1, 'max' (each "
                   "submap's extent, as the released benchmark; the presets' default), 'crop' "
                   "(the crop half-size: one metric cell for every submap and sensor) or a number")
    p.add_argument("--train-spacing", type=positive_float,
                   help="metres between training submaps (default: the preset's)")
    p.add_argument("--workers", type=positive_int,
                   help="processes building runs side by side (default: one a CPU, at most 8 "
                   "and the number of runs; each holds one run's scans in memory)")
    p.add_argument("--seed", type=non_negative_int, default=0,
                   help="another seed gives another town")
    p.set_defaults(func=run)
