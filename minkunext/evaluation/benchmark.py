"""Evaluate a model on benchmark areas: embed every submap once, then the recall protocol."""
from __future__ import annotations

import logging
from dataclasses import replace
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np
from torch import nn

from ..contract import check_frame, contract_of, recorded_frame, resolve_cell_size
from ..data.pnv import Area, build_evaluation_sets, get_area, list_runs, read_submaps
from ..data.pnv.sensors import require_sensors
from ..embedding import embed_clouds
from .recall import evaluate_descriptors
from .sensors import pair_name, recall_by_sensor

log = logging.getLogger(__name__)


def _drop_entries(database_sets, query_sets, bad: set):
    """Remove submaps whose file is in ``bad`` from both sets, re-indexing the positives."""
    new_db, remap = [], []
    for d in database_sets:
        keep = [k for k in sorted(d) if d[k]["query"] not in bad]
        remap.append({old: new for new, old in enumerate(keep)})
        new_db.append({new: d[old] for new, old in enumerate(keep)})
    new_q = []
    for qs in query_sets:
        out = {}
        for k in sorted(qs):
            q = qs[k]
            if q["query"] in bad:
                continue
            entry = {key: v for key, v in q.items() if not isinstance(key, int)}
            for run, pos in q.items():
                if isinstance(run, int):
                    entry[run] = [remap[run][p] for p in pos if p in remap[run]]
            out[len(out)] = entry
        new_q.append(out)
    return new_db, new_q


def embed_area(model: nn.Module, benchmark_root, area, batch_size: int = 16, device=None,
               skip_bad: bool = False, quantization_size: Optional[float] = None,
               progress: bool = True, precision: str = "fp32") -> dict:
    """The evaluation sets of one area and their descriptors (``database_sets``,
    ``query_sets``, ``database_descriptors``, ``query_descriptors``, ``skipped``,
    ``num_submaps``), each submap embedded once; the arguments as :func:`evaluate_area`'s."""
    area = get_area(area)
    root = Path(benchmark_root)
    quantization_size = resolve_cell_size(model, quantization_size)
    db_sets, q_sets = build_evaluation_sets(root, area, check_files=not skip_bad)
    paths = sorted({e["query"] for d in db_sets for e in d.values()} |
                   {e["query"] for d in q_sets for e in d.values()})
    check_frame(contract_of(model), recorded_frame(root / p for p in paths),
                f"{area.name}: test submaps under {root}")
    clouds, kept, skipped = read_submaps([root / p for p in paths], area.points_per_submap,
                                         skip_bad)
    good = [paths[i] for i in kept]
    if skipped:
        bad = set(paths) - set(good)
        db_sets, q_sets = _drop_entries(db_sets, q_sets, bad)
    desc = embed_clouds(model, clouds, quantization_size, batch_size, device, progress=progress,
                        precision=precision)
    row = {p: i for i, p in enumerate(good)}
    dim = desc.shape[1]
    return {"database_sets": db_sets, "query_sets": q_sets,
            "database_descriptors": [desc[[row[d[k]["query"]] for k in sorted(d)]].reshape(
                len(d), dim) for d in db_sets],
            "query_descriptors": [desc[[row[q[k]["query"]] for k in sorted(q)]].reshape(
                len(q), dim) for q in q_sets],
            "skipped": skipped, "num_submaps": len(good)}


def _search(model: nn.Module) -> dict:
    """The model's own re-ranking search (e.g. Scan Context's), with its distances."""
    hook = getattr(model, "retrieval_search", None)
    return {} if hook is None else {
        "search": lambda db, q, k: hook(db, q, k, return_distances=True)}


def _describe(result: dict, root: Path, area: Area, embedded: dict) -> dict:
    """``result`` with the area's facts added: its name, radius, skipped files, submaps and
    run coverage (of ``area``'s own test runs)."""
    result["area"] = area.name
    result["eval_radius"] = float(area.eval_radius)  # true neighbours: within this (metres)
    result["skipped"] = embedded["skipped"]
    result["num_submaps"] = embedded["num_submaps"]
    result.update(run_coverage(root, area))
    return result


def _warn_missing_runs(result: dict, root: Path) -> None:
    if result["missing_runs"]:
        log.warning("%s: only %d of the protocol's %d test runs are under %s (missing: %s); its "
                    "figures are not comparable with published ones", result["area"],
                    result["runs_evaluated"], result["runs_in_protocol"], root,
                    ", ".join(result["missing_runs"]))


def evaluate_area(model: nn.Module, benchmark_root, area, batch_size: int = 16, device=None,
                  skip_bad: bool = False, quantization_size: Optional[float] = None,
                  progress: bool = True, precision: str = "fp32") -> dict:
    """Recall figures of one area; with ``skip_bad`` unreadable submaps are skipped and listed;
    ``quantization_size``: the model's contract's unless given (a contradiction is refused);
    submaps whose build records name another frame than the model's contract are refused
    before any embedding; ``precision``: of the embedding (see
    :func:`minkunext.embedding.embed_clouds`)."""
    area = get_area(area)
    root = Path(benchmark_root)
    e = embed_area(model, root, area, batch_size, device, skip_bad, quantization_size, progress,
                   precision)
    result = _describe(evaluate_descriptors(e["database_sets"], e["query_sets"],
                                            e["database_descriptors"], e["query_descriptors"],
                                            **_search(model)), root, area, e)
    _warn_missing_runs(result, root)
    return result


def evaluate_area_by_sensor(model: nn.Module, benchmark_root, area, batch_size: int = 16,
                            device=None, skip_bad: bool = False,
                            quantization_size: Optional[float] = None, progress: bool = True,
                            precision: str = "fp32") -> Dict[str, dict]:
    """Recall figures of one area for every (database sensor, query sensor) of its test runs
    (keys of :func:`minkunext.evaluation.sensors.pair_name`), each submap embedded once; an
    area recording no sensor per run is refused by name."""
    area = get_area(area)
    root = Path(benchmark_root)
    runs = list_runs(root, area, area.test_runs)
    known = require_sensors(area)
    if not runs:
        raise FileNotFoundError(f"{root / area.folder}: none of the test runs of {area.name!r}")
    present = replace(area, test_runs=tuple(runs))  # the order of the sets is the runs'
    e = embed_area(model, root, present, batch_size, device, skip_bad, quantization_size,
                   progress, precision)
    pairs = recall_by_sensor(e["database_sets"], e["query_sets"], e["database_descriptors"],
                             e["query_descriptors"], [known.get(r) for r in runs],
                             **_search(model))
    out = {pair_name(area.name, p): {**_describe(r, root, area, e), "sensors": list(p)}
           for p, r in pairs.items()}
    if out:  # coverage of the protocol's runs, not of the ones found
        _warn_missing_runs(next(iter(out.values())), root)
    return out


def run_coverage(benchmark_root, area: Area) -> dict:
    """How many of the area's test runs are present: ``runs_evaluated``, ``runs_in_protocol``
    (the area's named runs; every run found when it names none) and the ``missing_runs``."""
    found = list_runs(Path(benchmark_root), area, area.test_runs)
    protocol = list(area.test_runs) if area.test_runs is not None else found
    return {"runs_evaluated": len(found), "runs_in_protocol": len(protocol),
            "missing_runs": [r for r in protocol if r not in found]}


def evaluate(model: nn.Module, benchmark_root, areas: Sequence[str] = ("oxford", "university",
                                                                         "residential", "business"),
             batch_size: int = 16, device=None, skip_bad: bool = False,
             progress: bool = True, precision: str = "fp32",
             quantization_size: Optional[float] = None,
             by_sensor: bool = False) -> Dict[str, dict]:
    """Per-area results and their mean (areas weighted equally) under key ``'mean'``; the cell
    size and frame are the model's contract's (see :func:`evaluate_area`). ``by_sensor``: one
    result per area and (database sensor, query sensor) instead, and no mean (see
    :func:`evaluate_area_by_sensor`)."""
    resolved = [get_area(a) for a in areas]  # an unknown area fails before any embedding
    quantization_size = resolve_cell_size(model, quantization_size)
    kw = dict(quantization_size=quantization_size, progress=progress, precision=precision)
    if by_sensor:
        for area in resolved:  # refused before any embedding
            require_sensors(area)
        return {k: r for area in resolved for k, r in evaluate_area_by_sensor(
            model, benchmark_root, area, batch_size, device, skip_bad, **kw).items()}
    results = {area.name: evaluate_area(model, benchmark_root, area, batch_size, device, skip_bad,
                                        **kw)
               for area in resolved}
    results["mean"] = mean_of(results)
    return results


def mean_of(results: Dict[str, dict]) -> dict:
    """Equal-weight mean over the areas; run counts summed where the areas carry them."""
    per = [r for k, r in results.items() if k != "mean"]
    mean = {"ar@1": float(np.mean([r["ar@1"] for r in per])),
            "ar@1%": float(np.mean([r["ar@1%"] for r in per])),
            "recall_at_n": [float(v) for v in np.mean([r["recall_at_n"] for r in per], axis=0)]}
    for key in ("f1_max", "r@100%p"):  # open-set figures, where every area has them
        if per and all(r.get(key) is not None for r in per):
            mean[key] = float(np.mean([r[key] for r in per]))
    if per and all("runs_in_protocol" in r for r in per):
        for key in ("runs_evaluated", "runs_in_protocol"):
            mean[key] = int(sum(r[key] for r in per))
    return mean


__all__: List[str] = ["embed_area", "evaluate", "evaluate_area", "evaluate_area_by_sensor",
                      "mean_of", "run_coverage"]
