"""Losses, one a file."""
from .truncated_smooth_ap import TruncatedSmoothAP, euclidean_similarity

__all__ = ["TruncatedSmoothAP", "euclidean_similarity"]
