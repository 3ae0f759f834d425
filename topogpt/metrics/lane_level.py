"""`LaneLevelMetrics`: M-P, M-R, M-T (OpenLane-V2 devkit v2.1 semantics) as a torchmetrics Metric."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torchmetrics import Metric
from torchmetrics.utilities.data import dim_zero_cat

from topogpt.data.scene.lane_graph import LaneGraph
from topogpt.metrics.functional.lane_level import (
    THRESHOLDS,
    LaneFrameRecord,
    check_pairs,
    graph_frame_records,
    lane_level_compute,
    resolve_scored,
)

_STATES = ("sizes", "conf", "match", "gt_topology", "pred_topology")


class LaneLevelMetrics(Metric):
    """Lane-level M-P, M-R, M-T and P@t / R@t over frames of LaneGraphs (docs/metrics.md, lane level).

    `update` does the distances and the greedy matchings and keeps one compact record per frame
    (confidences, matches, both topologies) in list states reduced with "cat"; `compute` pools the
    records, so the matching-based pooling is exact under DDP and uneven frame counts.

    Args:
        thresholds: Frechet matching thresholds, metres.
        scored: use lane scores (PR curve, best-F1 operating point, DET_l); None: decided on the
            first update (scored iff every prediction carries `scores`).
        kwargs: torchmetrics Metric arguments.

    Example:
        >>> m = LaneLevelMetrics()
        >>> m.update(pred_graphs, gt_graphs)  # doctest: +SKIP
        >>> m.compute()["M-R"]  # doctest: +SKIP
    """

    is_differentiable = False
    higher_is_better = True
    full_state_update = False

    def __init__(self, thresholds: Sequence[float] = THRESHOLDS, scored: bool | None = None, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        thresholds = tuple(float(t) for t in thresholds)
        if not thresholds or any(t <= 0 for t in thresholds):
            raise ValueError(f"LaneLevelMetrics: thresholds must be positive, got {thresholds}")
        if scored not in (None, True, False):
            raise ValueError(f"LaneLevelMetrics: scored must be None, True or False, got {scored!r}")
        self.thresholds = thresholds
        self.scored = scored
        for name in _STATES:
            self.add_state(name, default=[], dist_reduce_fx="cat")

    def update(self, preds: Sequence[LaneGraph], targets: Sequence[LaneGraph]) -> None:
        """Add frames: predicted and GT LaneGraphs (z optional, scores optional)."""
        check_pairs(preds, targets, "LaneLevelMetrics.update")
        scored = resolve_scored(preds, self.scored)
        if self.scored is None and len(preds):
            self.scored = scored
        for r in graph_frame_records(preds, targets, self.thresholds, scored):  # batched over the frames
            self.sizes.append(torch.tensor([r.num_gt, r.num_pred], dtype=torch.int64, device=self.device))
            for name, arr in (
                ("conf", r.conf),
                ("match", r.match),
                ("gt_topology", r.gt_topology),
                ("pred_topology", r.pred_topology),
            ):
                getattr(self, name).append(torch.as_tensor(np.ascontiguousarray(arr).ravel(), device=self.device))

    def _records(self) -> list[LaneFrameRecord]:
        if isinstance(self.sizes, list) and len(self.sizes) == 0:
            return []
        flat = {name: dim_zero_cat(getattr(self, name)).cpu().numpy() for name in _STATES}
        sizes = flat["sizes"].reshape(-1, 2)
        n_t = len(self.thresholds)
        out = []
        off = dict.fromkeys(_STATES[1:], 0)
        for g, p in sizes.tolist():
            take = {"conf": p, "match": n_t * p, "gt_topology": g * g, "pred_topology": p * p}
            parts = {}
            for name, n in take.items():
                parts[name] = flat[name][off[name] : off[name] + n]
                off[name] += n
            out.append(
                LaneFrameRecord(
                    parts["conf"].astype(np.float64),
                    parts["match"].astype(np.int64).reshape(n_t, p),
                    parts["gt_topology"].astype(np.float64).reshape(g, g),
                    parts["pred_topology"].astype(np.float64).reshape(p, p),
                )
            )
        return out

    def compute(self) -> dict[str, torch.Tensor]:
        """Metrics as float64 tensors (fractions); scored mode adds DET_l, TOP_ll, F1, cutoff, PR-curve."""
        out = lane_level_compute(self._records(), self.thresholds, bool(self.scored))
        return {k: torch.as_tensor(v, dtype=torch.float64) for k, v in out.items()}
