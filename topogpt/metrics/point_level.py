"""`PointLevelMetrics`: G-IoU, SDA, G-F1, T-F1, JT-F1, APLS (CGNet semantics) as a torchmetrics Metric."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torchmetrics import Metric

from topogpt.data.scene.lane_graph import LaneGraph
from topogpt.metrics.functional.lane_level import check_pairs
from topogpt.metrics.functional.point_level import (
    POINT_METRICS,
    PointLevelConfig,
    point_level_compute,
    point_level_frame,
    resolve_config,
)


class PointLevelMetrics(Metric):
    """Point-level graph metrics per frame, then the NaN-skipping mean over frames (docs/metrics.md).

    States are per-metric sums and counts of the defined (non-NaN) per-frame values, reduced with
    "sum", so DDP gives the same means as one process.

    Args:
        preset: "openlanev2" (defaults), "cgnet_reference" (CGNet's evaluator code), "cgnet_nuscenes"
            (the same after CGNet's nuScenes crop), or a
            `PointLevelConfig`.
        kwargs: any `PointLevelConfig` field (e.g. ``match_radius=1.0``) and torchmetrics Metric
            arguments.
    """

    is_differentiable = False
    higher_is_better = True
    full_state_update = False

    def __init__(self, preset: str | PointLevelConfig = "openlanev2", **kwargs: Any) -> None:
        params = {k: kwargs.pop(k) for k in list(kwargs) if k in PointLevelConfig.__dataclass_fields__}
        super().__init__(**kwargs)
        self.config = resolve_config(preset, **params)
        n = len(POINT_METRICS)
        self.add_state("sums", default=torch.zeros(n, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("counts", default=torch.zeros(n, dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, preds: Sequence[LaneGraph], targets: Sequence[LaneGraph]) -> None:
        """Add frames: predicted and GT LaneGraphs."""
        check_pairs(preds, targets, "PointLevelMetrics.update")
        for p, t in zip(preds, targets, strict=False):
            v = point_level_frame(p, t, self.config)
            ok = ~np.isnan(v)
            self.sums += torch.as_tensor(np.where(ok, v, 0.0), dtype=torch.float64, device=self.sums.device)
            self.counts += torch.as_tensor(ok, dtype=torch.float64, device=self.counts.device)

    def compute(self) -> dict[str, torch.Tensor]:
        """Means over frames as float64 tensors (NaN for a metric no frame defines)."""
        out = point_level_compute(self.sums.cpu().numpy(), self.counts.cpu().numpy())
        return {k: torch.as_tensor(v, dtype=torch.float64) for k, v in out.items()}
