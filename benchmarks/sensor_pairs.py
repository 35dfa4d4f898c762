"""Cross-sensor retrieval of trained models on a town that records two sensors: AR@1 for every
(database sensor, query sensor) of its test runs, each model beside the training-free occupancy
grid, with 95 % intervals and the paired differences, one results folder per sensor pair.

Each model's figures are kept in NAME/methods.json as soon as it is evaluated: run again with
more --model entries to add them (a label already there is not evaluated again).

Run: python benchmarks/sensor_pairs.py --town BENCH --model LABEL=CHECKPOINT [...]
     [--name sensor-pairs] [--batch-size 16]
     -> TOWN/NAME/<database sensor>-db_<query sensor>-queries/results.{md,json}, summary.md
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Dict, List, Tuple

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from _common import machine_line  # noqa: E402

OCCUPANCY = "occupancy grid (training-free)"
KEEP = ("ar@1", "ar@1%", "recall_at_n", "hits")


def parse_models(entries: List[str]) -> List[Tuple[str, Path]]:
    """``LABEL=CHECKPOINT`` pairs, each checkpoint a file; refuses a malformed or repeated one."""
    out: List[Tuple[str, Path]] = []
    for e in entries:
        label, sep, path = e.partition("=")
        if not sep or not label or not path:
            raise ValueError(f"--model: expected LABEL=CHECKPOINT, got {e!r}")
        if not Path(path).is_file():
            raise ValueError(f"--model {label}: no checkpoint file {path}")
        if label in dict(out) or label == OCCUPANCY:
            raise ValueError(f"--model: label {label!r} given twice or reserved")
        out.append((label, Path(path)))
    return out


def folder_name(pair: Tuple[str, str]) -> str:
    return f"{pair[0]}-db_{pair[1]}-queries"


def summary_markdown(methods: Dict[str, Dict[str, dict]], pairs: List[Tuple[str, str]],
                     machine: str) -> str:
    """One row per method, one AR@1 [95 % interval] column per sensor pair."""
    head = " | ".join(f"db {a} / q {b}" for a, b in pairs)
    lines = [f"# AR@1 per (database sensor, query sensor)\n\n{machine}\n",
             f"| method | {head} |", "| --- |" + " --- |" * len(pairs)]
    for name, by_pair in methods.items():
        cells = []
        for p in pairs:
            r = by_pair.get(folder_name(p))
            cells.append("-" if r is None else
                         f"{r['ar@1']:.1f} [{r['ar@1_ci'][0]:.1f}, {r['ar@1_ci'][1]:.1f}]")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--town", required=True, help="a town recording a sensor per run")
    ap.add_argument("--model", nargs="+", default=[], metavar="LABEL=CHECKPOINT")
    ap.add_argument("--name", default="sensor-pairs", help="output folder under the town")
    ap.add_argument("--batch-size", type=int, default=16)
    args = ap.parse_args()
    try:
        models = parse_models(args.model)
    except ValueError as e:
        ap.error(str(e))

    from minkunext.atomic import atomic_write_bytes
    from minkunext.data.pnv.areas import find_area
    from minkunext.evaluation.benchmark import evaluate_area_by_sensor
    from minkunext.evaluation.report import write_methods
    from minkunext.models import load_pretrained
    from sensor_gap import occupancy_recall_by_sensor

    from minkunext.data.pnv.sensors import require_sensors
    town = Path(args.town)
    area = find_area(town)
    if area is None:
        ap.error(f"--town {town}: no synth/area.json (not a generated town)")
    try:
        require_sensors(area)
    except ValueError as e:
        ap.error(f"--town {town}: {e}")
    out = town / args.name
    out.mkdir(parents=True, exist_ok=True)
    state = out / "methods.json"
    # method -> folder of the sensor pair -> figures (with the hit table)
    methods: Dict[str, Dict[str, dict]] = json.loads(state.read_text()) if state.is_file() else {}
    machine = machine_line()
    print(machine)

    def keep(name: str, by_pair: Dict[Tuple[str, str], dict]) -> None:
        methods[name] = {folder_name(p): {**{k: r[k] for k in KEEP}, "sensors": list(p)}
                         for p, r in by_pair.items()}
        atomic_write_bytes(state, json.dumps(methods).encode())

    if OCCUPANCY not in methods:
        keep(OCCUPANCY, occupancy_recall_by_sensor(town, area))
    for label, path in models:
        if label in methods:
            print(f"{label}: kept from {state}")
            continue
        model = load_pretrained(path)
        got = evaluate_area_by_sensor(model, town, area, batch_size=args.batch_size,
                                      progress=False)
        keep(label, {tuple(r["sensors"]): r for r in got.values()})
        print(f"{label}: " + ", ".join(f"{k.split(': ', 1)[1]} {r['ar@1']:.1f}"
                                       for k, r in got.items()), flush=True)
    pair_of = {f: tuple(r["sensors"]) for by_pair in methods.values() for f, r in by_pair.items()}
    folders = sorted(pair_of)
    pairs = [pair_of[f] for f in folders]
    with_ci: Dict[str, Dict[str, dict]] = {n: {} for n in methods}
    for f in folders:
        here = {n: by_pair[f] for n, by_pair in methods.items() if f in by_pair}
        files = write_methods(here, out / f, f"{area.name}, {f}", extra={"machine": machine})
        res = json.loads(files["json"].read_text())
        for n, r in res["methods"].items():
            with_ci[n][f] = r
        for p in res["paired"]:
            if p["b"] == OCCUPANCY or p["a"] == OCCUPANCY:
                lo, hi = p["ar@1_ci"]
                print(f"{f}: {p['a']} - {p['b']}: {p['ar@1']:+.1f} [{lo:+.1f}, {hi:+.1f}]")
    md = summary_markdown(with_ci, pairs, machine)
    atomic_write_bytes(out / "summary.md", md.encode())
    print("\n" + md + f"\nwrote {out / 'summary.md'} and one folder per sensor pair")


if __name__ == "__main__":
    main()
