"""Pre-training augmentation (TopoGPT section 3.5).

- `GlobalAugment`: one random mirror / rotation / translation applied to the LaneGraph *before* the
  raster and the tokens are made from it, so the two always agree. The sample builder
  (`topogpt.data.batches.pipeline.SampleBuilder`) then crops the result back to its BEV box (a lane leaving the box
  is cut there, edges survive only where both endpoints stay).
- `ConditionDegradation`: degrade only the raster condition; the token target keeps every lane.
  With probability `p_null` the condition is dropped entirely (null condition: zero raster and the
  scene encoder's null path); otherwise each lane is removed from the raster with a rate
  r ~ U(0, max_drop_rate) drawn per sample.

Both take an explicit `numpy.random.Generator`, so a worker seeded per (epoch, index) reproduces
its samples exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from topogpt.data.scene.lane_graph import LaneGraph


@dataclass(frozen=True)
class GlobalAugment:
    """Random global SE(2) + mirror augmentation of a lane graph.

    Defaults (the paper gives none): mirror with p = 0.5, rotation U(-15 deg, 15 deg), translation
    U(-4, 4) m along x and U(-2, 2) m along y; chosen so the BEV window keeps most of a scene whose
    lanes were cut to that same window. The result is not cropped: crop it to the box it is drawn in.

    Args:
        p_mirror: probability of the left-right mirror (y -> -y).
        max_rotation: rotation drawn from U(-max_rotation, max_rotation), radians.
        max_translation: (tx, ty) maxima, metres, drawn from U(-t, t) per axis.
    """

    p_mirror: float = 0.5
    max_rotation: float = float(np.deg2rad(15.0))
    max_translation: tuple[float, float] = (4.0, 2.0)

    def __post_init__(self) -> None:
        if not 0.0 <= self.p_mirror <= 1.0:
            raise ValueError(f"GlobalAugment: p_mirror must be in [0, 1], got {self.p_mirror}")
        if self.max_rotation < 0 or min(self.max_translation) < 0:
            raise ValueError("GlobalAugment: max_rotation and max_translation must be >= 0")

    def sample(self, rng: np.random.Generator, n: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Draw n parameter sets: mirror (n,) bool, theta (n,) radians, translation (n, 2) metres."""
        mirror = rng.random(n) < self.p_mirror
        theta = rng.uniform(-self.max_rotation, self.max_rotation, n)
        shift = rng.uniform(-1.0, 1.0, (n, 2)) * np.asarray(self.max_translation, dtype=np.float64)
        return mirror, theta, shift

    def apply(self, graph: LaneGraph, mirror: bool, theta: float, translation: tuple[float, float]) -> LaneGraph:
        """Mirror (optional), then rotate and translate."""
        g = graph.mirror() if mirror else graph
        if theta or translation[0] or translation[1]:
            g = g.transform(theta, translation)
        return g

    def __call__(self, graph: LaneGraph, rng: np.random.Generator) -> LaneGraph:
        """Augment one scene with freshly drawn parameters."""
        mirror, theta, shift = self.sample(rng)
        return self.apply(graph, bool(mirror[0]), float(theta[0]), (float(shift[0, 0]), float(shift[0, 1])))

    def union(self, union: LaneGraph, n: int, rng: np.random.Generator) -> LaneGraph:
        """Augment the n scenes of a `LaneGraph.union` at once, each with its own draw."""
        mirror, theta, shift = self.sample(rng, n)
        return self.apply_union(union, mirror, theta, shift)

    def apply_union(self, union: LaneGraph, mirror: np.ndarray, theta: np.ndarray, shift: np.ndarray) -> LaneGraph:
        """`apply` with per-scene parameters (n,), (n,), (n, 2) on a union (ids = scene index)."""
        s = union.ids
        pts = union.lanes.astype(np.float64)  # (M, K, 2)
        y = np.where(mirror[s][:, None], -pts[..., 1], pts[..., 1])
        c, si = np.cos(theta)[s][:, None], np.sin(theta)[s][:, None]
        out = np.stack([c * pts[..., 0] - si * y, si * pts[..., 0] + c * y], axis=-1) + shift[s][:, None, :]
        return LaneGraph._raw(out.astype(np.float32), union.edges, union.z, union.ids, union.scores, union.name)


@dataclass(frozen=True)
class Condition:
    """The (degraded) raster condition of one sample."""

    graph: LaneGraph
    """Lanes to draw into the raster (a subset of the target's lanes)."""
    null: bool
    """True: no condition at all (zero raster, the scene encoder's null path)."""
    kept: np.ndarray
    """(M,) bool, which target lanes are drawn."""


@dataclass(frozen=True)
class ConditionDegradation:
    """Degrade the scene condition, never the target.

    Args:
        p_null: probability of a null condition (default 0.1).
        max_drop_rate: per-sample lane drop rate r ~ U(0, max_drop_rate) (default 0.5).
        enabled: False turns it off (ablation "without C.D."): every lane drawn, never null.
    """

    p_null: float = 0.1
    max_drop_rate: float = 0.5
    enabled: bool = True

    def __post_init__(self) -> None:
        if not (0.0 <= self.p_null <= 1.0 and 0.0 <= self.max_drop_rate <= 1.0):
            raise ValueError(
                "ConditionDegradation: p_null and max_drop_rate must be in [0, 1], "
                f"got {self.p_null}, {self.max_drop_rate}"
            )

    def union(self, union: LaneGraph, n: int, rng: np.random.Generator) -> tuple[LaneGraph, np.ndarray]:
        """Conditions for the n scenes of a union at once: (union of the lanes to draw, null (n,) bool)."""
        if not self.enabled:
            return union, np.zeros(n, bool)
        null = rng.random(n) < self.p_null
        rate = rng.uniform(0.0, self.max_drop_rate, n)
        kept = (rng.random(union.num_lanes) >= rate[union.ids]) & ~null[union.ids]
        return union.subset(kept), null

    def __call__(self, graph: LaneGraph, rng: np.random.Generator) -> Condition:
        """Draw the condition for `graph` (the token target stays `graph`)."""
        m = graph.num_lanes
        if not self.enabled:
            return Condition(graph, False, np.ones(m, bool))
        if rng.random() < self.p_null:
            return Condition(graph.subset(np.zeros(m, bool)), True, np.zeros(m, bool))
        rate = rng.uniform(0.0, self.max_drop_rate) if self.max_drop_rate else 0.0
        kept = rng.random(m) >= rate
        if kept.all():
            return Condition(graph, False, kept)
        return Condition(graph.subset(kept), False, kept)
