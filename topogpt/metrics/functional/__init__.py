"""Functional twins of the metrics in `topogpt.metrics` (numpy; one call over lists of frames)."""

from topogpt.metrics.functional.lane_level import lane_level_metrics
from topogpt.metrics.functional.point_level import point_level_metrics

__all__ = ["lane_level_metrics", "point_level_metrics"]
