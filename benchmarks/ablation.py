"""The paper's ablation (G1.1 ... R5.3, "From MinkUNet to MinkUNeXt") trained here: every
registered ``minkunext-ablation-*`` variant trained on one town at one fixed budget, the same
recipe and seed, scaled to one width, evaluated on the same queries. Writes the paper's table
layout with AR@1 intervals, the paper's Oxford AR@1 beside, each variant's paired difference
against the final MinkUNeXt (R5.3), and, for each step of the paper's path whose ordering the
paper states, whether it holds here, is reversed, or the interval cannot decide.

Each variant trains in its own folder and is evaluated as soon as it is trained (results are
rewritten after each); stop any time (Ctrl-C) and run the same command again to go on.

Run: python benchmarks/ablation.py --town BENCH [--preset bench] [--protocol same-sensor]
     [--epochs 3] [--width 0.25] [--variants g1.1 g3.2 r5.3 ...] [--config demo]
     [--set k=v ...] [--block-option norm=layer ...] [--name NAME]
     -> TOWN/NAME (default ablation[-PROTOCOL])/results.{md,json}, ablation.md, one training
        folder per variant
"""
from __future__ import annotations

import dataclasses
import inspect
import json
import sys
import time
from typing import Dict, List, Optional, Sequence, Tuple

import torch

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from _common import (machine_line, open_protocol, town_parser,  # noqa: E402
                     train_and_evaluate)

PREFIX = "minkunext-ablation-"
FINAL = "r5.3"  # = the released MinkUNeXt
# the orderings the paper's text states, (worse, better): G1 "92.2 -> 92.8", G2.2 "93.3",
# G3.2 "93.3 -> 96.3", G4 "96.3 -> 92.8 (rejected)", R3.2 "97.0", R4 "97.4", final "97.5"
PAPER_ORDER: Tuple[Tuple[str, str], ...] = (
    ("g1.1", "g1.3"), ("g1.3", "g2.2"), ("g2.2", "g3.2"), ("g4", "g3.2"), ("g3.2", "r3.2"),
    ("r3.2", "r4"), ("r4", "r5.3"))


def variants() -> List[str]:
    """The registered ablation steps in the paper's order (g1.1 ... r5.3)."""
    from minkunext.models import list_models
    return [n[len(PREFIX):] for n in list_models() if n.startswith(PREFIX)]


def scaled_options(step: str, width: float, descriptor_dim: Optional[int],
                   init: Optional[str], block_options: Optional[Dict] = None) -> Dict:
    """Model options of a variant at ``width`` times its channels (stem included, >= 4 each);
    ``block_options`` replace those entries of the variant's own (e.g. ``{"norm": "layer"}``)."""
    from minkunext.models.minkunext import MinkUNeXt
    from minkunext.models.registry import model_config
    cfg = model_config(PREFIX + step)
    init_dim = inspect.signature(MinkUNeXt).parameters["init_dim"].default
    out = {"planes": tuple(max(4, int(round(p * width))) for p in cfg["planes"]),
           "init_dim": max(4, int(round(init_dim * width)))}
    if descriptor_dim is not None:
        out["descriptor_dim"] = descriptor_dim
    if init is not None:
        out["init"] = init
    if block_options:
        out["block_options"] = {**cfg.get("block_options", {}), **block_options}
    return out


def parse_block_options(items: Sequence[str]) -> Dict:
    """``KEY=VALUE`` strings (values read as YAML, as ``--set`` reads them) into a dict;
    ValueError naming a bad one."""
    import yaml
    from minkunext.training.config import yaml_load
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"--block-option: expected KEY=VALUE, got {item!r}")
        try:
            out[key.strip()] = yaml_load(value)
        except yaml.YAMLError as e:
            raise ValueError(f"--block-option {item!r}: value is not valid YAML "
                             f"({' '.join(str(e).split())})") from None
    return out


def verdict(diff: float, ci: Tuple[float, float]) -> str:
    """'holds' / 'reversed' / 'undecided' for a paired difference better - worse."""
    if ci[0] > 0:
        return "holds"
    if ci[1] < 0:
        return "reversed"
    return "undecided"


def ablation_markdown(res: Dict, labels: Dict[str, str], meta: Dict[str, Dict]) -> str:
    """The paper's table (ID, change, paper AR@1, AR@1 here, minus the final) and its
    orderings, from a ``results.json`` of the variants (``labels``: step -> method name)."""
    from minkunext.models.registry import model_entry
    methods = res["methods"]
    paired = {(p["a"], p["b"]): p for p in res.get("paired", [])}

    def diff(a: str, b: str) -> Optional[Tuple[float, Tuple[float, float]]]:
        """AR@1 of method a minus method b, paired, with its interval."""
        if (a, b) in paired:
            p = paired[(a, b)]
            return p["ar@1"], tuple(p["ar@1_ci"])
        if (b, a) in paired:
            p = paired[(b, a)]
            return -p["ar@1"], (-p["ar@1_ci"][1], -p["ar@1_ci"][0])
        return None

    final = labels.get(FINAL)
    rows = ["| ID | change | paper AR@1 (Oxford) | AR@1 here | AR@1% here | minus final (paired) "
            "| parameters | training min |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    changed = res.get("block_options")
    if changed:  # not the paper's variants: say so above the table
        said = ", ".join(f"{k}={v}" for k, v in changed.items())
        rows[:0] = [f"Every variant trained with its block options changed ({said}): these are "
                    "not the paper's variants.", ""]
    for step, label in labels.items():
        m = methods[label]
        e = model_entry(PREFIX + step)
        paper = f"{e.oxford_ar1:.1f}" if e.oxford_ar1 is not None else "-"
        d = diff(label, final) if final and label != final else None
        dtxt = f"{d[0]:+.1f} [{d[1][0]:+.1f}, {d[1][1]:+.1f}]" if d else "-"
        lo, hi = m["ar@1_ci"]
        info = meta.get(step, {})
        rows.append(f"| {step.upper()} | {e.description} | {paper} | {m['ar@1']:.1f} [{lo:.1f}, "
                    f"{hi:.1f}] | {m['ar@1%']:.1f} | {dtxt} | {info.get('parameters', 0) / 1e6:.2f} M "
                    f"| {info.get('training_s', 0) / 60:.1f} |")
    rows += ["", "| the paper's step (worse -> better) | better minus worse here (paired) | "
             "here |", "| --- | --- | --- |"]
    shown = len(rows)
    for worse, better in PAPER_ORDER:
        if worse not in labels or better not in labels:
            continue
        d = diff(labels[better], labels[worse])
        if d is None:
            continue
        rows.append(f"| {worse.upper()} -> {better.upper()} | {d[0]:+.1f} [{d[1][0]:+.1f}, "
                    f"{d[1][1]:+.1f}] | {verdict(*d)} |")
    if len(rows) == shown:
        rows[-3:] = ["(no step of the paper's path has both of its variants trained)"]
    return "\n".join(rows) + "\n"


def _in_paper_order(labels: Dict[str, str], res: Dict) -> Dict[str, str]:
    """The evaluated steps of ``labels``, in the paper's order."""
    return {s: labels[s] for s in variants() if s in labels and labels[s] in res["methods"]}


def main() -> None:
    ap = town_parser(__doc__)
    ap.add_argument("--epochs", type=int, default=3, help="the one budget of every variant")
    ap.add_argument("--width", type=float, default=0.25,
                    help="channel multiplier of every variant (1: the paper's sizes)")
    ap.add_argument("--variants", nargs="+", help="steps to train (default: all registered)")
    ap.add_argument("--config", default="demo", help="training preset or YAML (every variant)")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE")
    ap.add_argument("--block-option", nargs="*", default=[], metavar="KEY=VALUE",
                    help="replace an entry of every variant's block options (e.g. norm=layer)")
    ap.add_argument("--name", help="output folder under the town")
    args = ap.parse_args()
    try:
        block_options = parse_block_options(args.block_option)
    except ValueError as e:
        ap.error(str(e))
    known = variants()
    steps = args.variants or known
    bad = [s for s in steps if s not in known]
    if bad:
        ap.error(f"--variants: unknown {bad}; the registered steps are {known}")
    if args.epochs < 1:
        ap.error("--epochs: must be >= 1")
    if not 0 < args.width <= 1:
        ap.error("--width: must be in (0, 1]")

    from minkunext.atomic import atomic_write_bytes
    from minkunext.evaluation.report import write_methods
    from minkunext.models.registry import parameter_count
    from minkunext.training.config import config_to_dict, load_config

    if block_options:  # every variant must build with them before anything trains
        from minkunext.models import create_model
        for step in steps:
            try:
                create_model(PREFIX + step, **scaled_options(step, 0.1, None, None, block_options))
            except (TypeError, ValueError) as e:
                ap.error(f"--block-option {args.block_option}: variant {step}: {e}")
    town, ts, area, val = open_protocol(args.town, args.preset, args.seed, args.protocol,
                                         args.holdout, args.holdout_database)
    out = town / (args.name or ("ablation" + (f"-{args.protocol}" if args.protocol else "")))
    out.mkdir(parents=True, exist_ok=True)
    base = load_config(args.config, ["val_every=0", "time_budget_s=null", f"epochs={args.epochs}"]
                       + list(args.set))
    previous = json.loads((out / "results.json").read_text()) \
        if (out / "results.json").is_file() else {}
    methods = previous.get("methods", {})
    meta = previous.get("variants", {})  # filled in as the variants are trained
    extra = {"variants": meta, "training_submaps": len(ts), "machine": machine_line(),
             "epochs": args.epochs, "width": args.width, "block_options": block_options}

    def step_config(step: str):
        opts = scaled_options(step, args.width, base.model_options.get("descriptor_dim"),
                              base.model_options.get("init"), block_options)
        return dataclasses.replace(base, model=PREFIX + step, model_options=opts), opts

    # variants an earlier call trained here with this call's recipe join the table
    labels = {s: s.upper() for s in variants() if s in meta and s.upper() in methods
              and meta[s].get("config") == config_to_dict(step_config(s)[0])}
    print(f"{len(ts)} training submaps, evaluated on {area.name}; {len(steps)} variants x "
          f"{args.epochs} epochs at width {args.width}")
    for step in dict.fromkeys(steps):  # in the order given (the table is in the paper's)
        cfg, opts = step_config(step)
        labels[step] = label = step.upper()
        if label in methods and meta.get(step, {}).get("config") == config_to_dict(cfg):
            continue
        run_dir = out / f"train-{step}"
        t0 = time.perf_counter()
        summary, r = train_and_evaluate(cfg, ts, town, area, run_dir, val)
        if r is None:
            return
        methods[label] = {k: r[k] for k in ("ar@1", "ar@1%", "recall_at_n", "hits")}
        meta[step] = {"config": config_to_dict(cfg), "training_s": summary["elapsed_s"],
                      "this_call_s": time.perf_counter() - t0,
                      "parameters": parameter_count(PREFIX + step, **opts)}
        files = write_methods(methods, out, area.name, extra=extra)
        res = json.loads(files["json"].read_text())
        got = res["methods"][label]
        print(f"{label}: AR@1 {got['ar@1']:.1f} [{got['ar@1_ci'][0]:.1f}, {got['ar@1_ci'][1]:.1f}]"
              f", trained {summary['elapsed_s'] / 60:.1f} min", flush=True)
        atomic_write_bytes(out / "ablation.md", ablation_markdown(
            res, _in_paper_order(labels, res), meta).encode())
    res = json.loads((out / "results.json").read_text())
    text = ablation_markdown(res, _in_paper_order(labels, res), meta)
    atomic_write_bytes(out / "ablation.md", text.encode())
    print("\n" + text + f"\nwrote {out / 'ablation.md'}, {out / 'results.md'}")


if __name__ == "__main__":
    torch.manual_seed(0)
    main()
