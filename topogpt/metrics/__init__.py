"""Lane-level (M-P, M-R, M-T) and point-level (G-IoU, SDA, G-F1, T-F1, JT-F1, APLS) metrics.

Definitions: docs/metrics.md. Stateful torchmetrics classes here, functional twins in
`topogpt.metrics.functional`.
"""

from topogpt.metrics.lane_level import LaneLevelMetrics
from topogpt.metrics.point_level import PointLevelMetrics

__all__ = ["LaneLevelMetrics", "PointLevelMetrics"]
