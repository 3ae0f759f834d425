"""From LaneGraphs to a training batch: augmentation, condition degradation, raster and tokens, batched.

`ScenePipeline` is what a DataLoader's `collate_fn` runs in the worker processes. It processes the
whole batch as one `LaneGraph.union` (one crop, one Bezier solve, one sort, one raster scatter for
all scenes) instead of scene by scene, which is what makes it fast; every step is the same code
that the per-scene API (`GlobalAugment.__call__`, `LaneTokenizer.encode`, `rasterize`) runs.

Output keys follow the batch contract of DESIGN.md: `tokens` (B, T) int64, `token_mask` (B, T)
bool, `raster` (B, 2, Y, X) float32, `null_condition` (B,) bool, `graph` (list of the augmented
target LaneGraphs, for metrics), plus `skips`, per-reason counts over the batch.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from topogpt.data.augment import ConditionDegradation, GlobalAugment
from topogpt.data.lane_graph import LaneGraph
from topogpt.data.raster import Rasterizer
from topogpt.data.tokenizer import LaneTokenizer


@dataclass
class ScenePipeline:
    """Batched sample construction.

    Args:
        tokenizer: the lane tokenizer (its `k` is the points per lane scenes are resampled to).
        rasterizer: raster settings.
        augment: global augmentation, None for none (validation, ablation "without G.A.").
        degradation: condition degradation, None for none (validation, ablation "without C.D.").
        max_length: pad tokens to this length (default: the longest sequence of the batch).
        keep_graphs: also return the augmented target graphs (metrics need them).
    """

    tokenizer: LaneTokenizer = field(default_factory=LaneTokenizer)
    rasterizer: Rasterizer = field(default_factory=Rasterizer)
    augment: GlobalAugment | None = None
    degradation: ConditionDegradation | None = None
    max_length: int | None = None
    keep_graphs: bool = True

    def __call__(self, graphs: Sequence[LaneGraph], rng: np.random.Generator) -> dict[str, Any]:
        """B scenes -> batch dict of numpy arrays (see the module docstring)."""
        n = len(graphs)
        k = self.tokenizer.k
        union = LaneGraph.union([g if g.num_points == k else g.resample(k) for g in graphs])
        if self.augment is not None:
            union = self.augment.union(union, n, rng)
        if self.degradation is not None:
            cond, null = self.degradation.union(union, n, rng)
        else:
            cond, null = union, np.zeros(n, bool)
        raster = self.rasterizer.union(cond, n)
        ids, mask, stats = self.tokenizer.encode_union(union, n, self.max_length)
        skips = dict(union.skips)
        for name, row in zip(("lanes_over_cap", "clipped_control_coords", "collapsed_lanes"), stats, strict=False):
            if row.any():
                skips[name] = int(row.sum())
        out: dict[str, Any] = {
            "tokens": ids,
            "token_mask": mask,
            "raster": raster,
            "null_condition": null,
            "skips": skips,
        }
        if self.keep_graphs:
            out["graph"] = union.split(n, names=[g.name for g in graphs])
        return out
