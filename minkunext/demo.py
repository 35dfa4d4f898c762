"""The demo: a synthetic town, a small MinkUNeXt trained on it with the paper's recipe scaled
down, and its recall beside the untrained network and training-free baselines."""
from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Callable, Dict, Optional, Sequence

from .files import PathLike


def town_or_reuse(out: PathLike, preset: str = "demo", seed: int = 0,
                  say: Callable[[str], None] = print, overwrite: bool = False,
                  workers: Optional[int] = 1):
    """The Area of the synthetic town in ``out``: generated (by ``workers`` processes, as
    ``generate_town``'s), or reused when its preset and seed match (a town of others is refused
    unless ``overwrite``)."""
    out = Path(out)
    from .data.pnv.areas import find_area
    from .data.synth.generate import generate_town, synth_stats_line
    marker = out / "synth" / "generated.json"
    want = {"preset": preset, "seed": seed}
    if marker.is_file():
        try:
            same = json.loads(marker.read_text()) == want
        except ValueError:
            same = False
        area = find_area(out) if same else None
        if area is not None:
            say(f"[1/4] using the town already generated in {out} (delete it to regenerate)")
            return area
    say(f"[1/4] generating the '{preset}' synthetic town (seed {seed}) in {out} ...")
    st = generate_town(out, preset, seed=seed, rebuild=overwrite, workers=workers)
    say(synth_stats_line(st))
    from .atomic import atomic_write_bytes
    atomic_write_bytes(marker, json.dumps(want).encode())
    return st["area"]


def train_or_reuse(root: PathLike, train_dir: PathLike, cfg, config_name: str, ts, area,
                   say: Callable[[str], None] = print, overwrite: bool = False):
    """Train ``cfg`` on ``ts`` into ``train_dir`` validating on ``area`` of ``root``, or reuse
    the model a finished run of the same config left there (resume an unfinished one); a run
    of another config there is refused unless ``overwrite``.
    Returns (checkpoint path, training history, whether training was interrupted)."""
    from .training.config import load_config
    from .training.trainer import Trainer
    train_dir = Path(train_dir)
    done, prev, hist = train_dir / "model.pth", train_dir / "config.yaml", train_dir / "history.json"
    same_config = prev.is_file() and load_config(prev) == cfg
    if done.is_file() and hist.is_file() and same_config:
        say(f"[3/4] using the model already trained in {train_dir} (delete it to retrain)")
        return done, json.loads(hist.read_text()), False
    if not same_config and not overwrite and (done.is_file() or (train_dir / "last.pth").is_file()):
        from .outputs import OutputError
        raise OutputError(f"{train_dir}: holds a training run of another config ({prev}); "
                          "--overwrite (overwrite=True) to retrain, or choose another --out")
    say(f"[3/4] training {cfg.model} {cfg.model_options or ''} on {len(ts)} training submaps, "
        f"{cfg.epochs} epochs (preset '{config_name}') ...")
    resume = (train_dir / "last.pth").is_file() and same_config
    summary = Trainer(cfg, ts, root, train_dir, val_areas=[(root, area)]).fit(
        resume=resume, overwrite=True)  # refused above unless the same config or overwrite
    return done, summary["history"], summary["status"] == "interrupted"


def run_demo(out: PathLike = "minkunext-demo", preset: str = "demo", seed: int = 0,
             config: str = "demo", overrides: Sequence[str] = (),
             say: Optional[Callable[[str], None]] = print, overwrite: bool = False,
             argv: Optional[Sequence[str]] = None, workers: Optional[int] = 1) -> Dict:
    """Generate (or reuse) the town, train (or reuse) the model, evaluate every method and write
    ``out/results/`` (results.md, results.json, recall.png, matches.png; ``argv``: the command
    line their provenance records, default this process's; ``workers``: the town's processes,
    None one a CPU, as ``generate_town``'s). Returns
    ``{"status": "completed" | "interrupted", "methods": ..., "files": ...}``."""
    import dataclasses

    import torch

    from .contract import contract_of
    from .data.pnv import build_evaluation_sets
    from .data.pnv.tuples import area_training_tuples
    from .evaluation.benchmark import evaluate_area
    from .evaluation.difficulty import difficulty_report
    from .evaluation.match_map import plot_match_map
    from .evaluation.provenance import method_provenance, run_provenance
    from .evaluation.report import write_methods
    from .models import create_model, load_pretrained
    from .training.config import config_to_dict, load_config
    say = say or (lambda _msg: None)
    t_start = time.perf_counter()
    out = Path(out)
    cfg = load_config(config, list(overrides))  # a bad config fails before any work
    area = town_or_reuse(out, preset, seed, say, overwrite, workers)
    diff = difficulty_report(out, area)
    say(f"[2/4] training-free baseline: a coarse occupancy-grid descriptor gets AR@1 "
        f"{diff['occupancy_ar@1']:.1f} %; overlap of same-place submaps "
        f"{diff['same_place_overlap']:.2f} vs 50 m apart {diff['far_overlap']:.2f}")
    ts = area_training_tuples(out, area)
    checkpoint, history, interrupted = train_or_reuse(out, out / "train", cfg, config, ts, area,
                                                      say, overwrite)
    if interrupted:
        say("training interrupted; run the demo again to continue")
        return {"status": "interrupted"}
    trained = load_pretrained(checkpoint)
    torch.manual_seed(cfg.seed)
    untrained = create_model(cfg.model, **cfg.model_options)
    # the same cell size and frame as the trained network (a config's --set quantization_size
    # too): the untrained baseline differs from it by its weights alone
    untrained.contract = dataclasses.replace(
        contract_of(trained), data_fingerprint=None, protocol=None, assumed=(),
        source="the trained model's cell and frame, untrained weights")
    say("[4/4] evaluating (PointNetVLAD protocol, 25 m) ...")
    trained_name = f"{cfg.model} trained ({config} preset)"
    methods: Dict[str, dict] = {}
    made_by: Dict[str, dict] = {}
    for name, model, ck in ((trained_name, trained, checkpoint),
                            (f"{cfg.model} untrained (same size)", untrained, None),
                            ("Scan Context (training-free)", create_model("scan_context"), None)):
        r = evaluate_area(model, out, area, batch_size=16, progress=False)
        methods[name] = {k: r[k] for k in ("ar@1", "ar@1%", "recall_at_n", "f1_max", "r@100%p",
                                           "hits", "eval_radius") if k in r}
        made_by[name] = method_provenance(model, name, str(ck) if ck else None)
    methods["occupancy grid (training-free)"] = {
        "ar@1": diff["occupancy_ar@1"], "ar@1%": diff["occupancy_ar@1%"],
        "recall_at_n": diff["occupancy_recall_at_n"], "hits": diff["occupancy_hits"]}
    made_by["occupancy grid (training-free)"] = {
        "method": "occupancy grid (training-free)", "model": "occupancy grid 8x8x4",
        "weights": "training-free", "checkpoint": None, "checkpoint_sha256": None,
        "contract": None}
    prov = run_provenance(methods[trained_name], made_by, argv)
    files = write_methods(methods, out / "results", area.name, provenance=prov, extra={
        "training": {"config": config_to_dict(cfg), "history": history,
                     "training_submaps": len(ts)},
        "town": {"preset": preset, "seed": seed}, "elapsed_s": time.perf_counter() - t_start})
    db_sets, q_sets = build_evaluation_sets(out, area)
    files["matches"] = out / "results" / "matches.png"
    counts = plot_match_map(db_sets, q_sets, methods[trained_name]["hits"], files["matches"],
                            title=f"{trained_name}: top-1 match of each query ({area.name})")
    say(files["markdown"].read_text())  # with 95 % intervals and paired differences
    say(f"top-1 map: {counts['correct']} correct, {counts['wrong']} wrong -> {files['matches']}")
    say("wrote " + ", ".join(str(p) for p in files.values())
        + f" in {time.perf_counter() - t_start:.0f} s")
    return {"status": "completed", "methods": methods, "files": files}
