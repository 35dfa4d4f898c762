"""Evaluation: the PointNetVLAD recall protocol, whole-benchmark evaluation, tables and plots.

The names below are imported on first use (the benchmark path pulls in torch and the data package).
"""
from typing import TYPE_CHECKING

from .._lazy import lazy_attributes

_WHERE = {
    "evaluate_descriptors": ".recall", "brute_force_search": ".recall",
    "evaluate": ".benchmark", "evaluate_area": ".benchmark", "run_coverage": ".benchmark",
    "results_markdown": ".report", "write_results": ".report",
}
__all__ = list(_WHERE)
__getattr__, __dir__ = lazy_attributes(__name__, _WHERE)

if TYPE_CHECKING:  # for editors and type checkers
    from .benchmark import evaluate, evaluate_area, run_coverage
    from .recall import brute_force_search, evaluate_descriptors
    from .report import results_markdown, write_results
