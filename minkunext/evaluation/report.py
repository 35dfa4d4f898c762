"""Results tables (Markdown + JSON, the paper's layout, published numbers beside ours) and the
Recall@N plot."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Dict

from ..atomic import atomic_write_bytes

COLUMNS = [("oxford", "Oxford"), ("university", "U.S."), ("residential", "R.A."),
           ("business", "B.D."), ("mean", "Mean")]

PUBLISHED = {  # AR@1 / AR@1% from the paper (REFERENCE.md)
    "MinkUNeXt baseline": {"oxford": (97.5, 99.3), "university": (88.9, 96.5),
                           "residential": (85.0, 91.3), "business": (85.2, 90.1), "mean": (89.1, 94.3)},
    "MinkUNeXt refined": {"oxford": (97.7, 99.3), "university": (98.7, 99.9),
                          "residential": (99.4, 99.9), "business": (97.7, 99.0), "mean": (98.3, 99.5)},
    "MinkLoc3Dv2 baseline": {"oxford": (96.3, 98.9), "university": (90.9, 96.7),
                             "residential": (86.5, 93.8), "business": (86.3, 91.2),
                             "mean": (90.0, 95.1)},
    "MinkLoc3Dv2 refined": {"oxford": (96.9, 99.1), "university": (99.0, 99.7),
                            "residential": (98.3, 99.4), "business": (97.6, 99.1),
                            "mean": (97.9, 99.3)},
}


def results_markdown(results: Dict[str, dict], label: str = "ours",
                     published: bool = True) -> str:
    """A Markdown table AR@1 / AR@1% per area and the mean, in the paper's column order; the
    paper's rows below ours when a benchmark area is among the results."""
    names = dict(COLUMNS)
    known = [k for k, _ in COLUMNS if k in results]
    cols = [k for k in known if k != "mean"] + [k for k in results if k not in names]
    if "mean" in results:
        cols.append("mean")
    lines = ["| | " + " | ".join(names.get(k, k) for k in cols) + " |",
             "| --- |" + " --- |" * len(cols)]
    lines.append(f"| {label} | " + " | ".join(
        f"{results[k]['ar@1']:.1f} / {results[k]['ar@1%']:.1f}" for k in cols) + " |")
    if published and any(k in names and k != "mean" for k in results):
        for name, row in PUBLISHED.items():
            lines.append(f"| {name} (paper) | " + " | ".join(
                f"{row[k][0]:.1f} / {row[k][1]:.1f}" if k in row else "-" for k in cols) + " |")
    return "\n".join(lines) + "\n"


def write_results(results: Dict[str, dict], out_dir, label: str = "ours",
                  published: bool = True) -> Dict[str, Path]:
    """results.md, results.json and recall.png in ``out_dir`` (each written atomically)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    md = results_markdown(results, label, published)
    atomic_write_bytes(out / "results.md", md.encode())
    atomic_write_bytes(out / "results.json", json.dumps(results, indent=1).encode())
    plot_recall(results, out / "recall.png")
    return {"markdown": out / "results.md", "json": out / "results.json", "plot": out / "recall.png"}


def plot_recall(results: Dict[str, dict], path) -> None:
    """PNG of Recall@N (N = 1..25) per area."""
    import io

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    for key, r in results.items():
        rec = r["recall_at_n"]
        ax.plot(range(1, len(rec) + 1), rec, marker="o", markersize=3,
                linestyle="--" if key == "mean" else "-", label=key)
    ax.set_xlabel("N (top-N candidates)")
    ax.set_ylabel("Recall@N (%)")
    ax.set_title("Recall@N")
    ax.grid(alpha=0.3)
    ax.legend()
    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def methods_markdown(methods: Dict[str, dict], area: str) -> str:
    """A Markdown table of several methods on one area: AR@1, AR@1%, Recall@5, Recall@25."""
    lines = [f"| method ({area}) | AR@1 | AR@1% | R@5 | R@25 |", "| --- | --- | --- | --- | --- |"]
    for name, r in methods.items():
        rec = r["recall_at_n"]
        lines.append(f"| {name} | {r['ar@1']:.1f} | {r['ar@1%']:.1f} | {rec[min(4, len(rec) - 1)]:.1f}"
                     f" | {rec[-1]:.1f} |")
    return "\n".join(lines) + "\n"


def write_methods(methods: Dict[str, dict], out_dir, area: str, extra: Dict = None) -> Dict[str, Path]:
    """results.md, results.json (``{"methods": {name: {...}}, ...extra}``) and recall.png."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out / "results.md", methods_markdown(methods, area).encode())
    payload = {"area": area, "methods": methods, **(extra or {})}
    atomic_write_bytes(out / "results.json", json.dumps(payload, indent=1).encode())
    plot_recall(methods, out / "recall.png")
    return {"markdown": out / "results.md", "json": out / "results.json", "plot": out / "recall.png"}
