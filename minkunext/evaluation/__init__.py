"""Evaluation: the PointNetVLAD recall protocol, whole-benchmark evaluation, tables and plots."""
from .recall import brute_force_search, evaluate_descriptors


def evaluate(*args, **kwargs):
    """See :func:`minkunext.evaluation.benchmark.evaluate`."""
    from .benchmark import evaluate as _evaluate
    return _evaluate(*args, **kwargs)


__all__ = ["evaluate_descriptors", "brute_force_search", "evaluate"]
