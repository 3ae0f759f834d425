"""The update half of the lane-level metrics: lane points and topology of a frame, the devkit's greedy
matching at every threshold, and the compact per-frame `LaneFrameRecord` that `lane_level_compute`
(`topogpt.metrics.functional.lane_level`, which re-exports these names) pools.

Definitions: docs/metrics.md, "Lane level": the inputs and step 4. Distances: `lane_distances`. Every frame of a
batch is matched at once (`_greedy_batch`), with the values of the per-frame devkit loop.

Shape letters: G GT lanes, P predicted lanes, K points per lane, T thresholds.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from topogpt.data.scene.geometry import resample_lanes
from topogpt.data.scene.lane_graph import LaneGraph
from topogpt.metrics.functional.lane_distances import (
    FILL_DISTANCE,
    THRESHOLDS,
    _frames_lanes,
    _offsets,
    _pair_batches,
    _PairBatch,
)

#: Points per lane when scoring (OpenLane-V2 annotations have 11).
NUM_POINTS = 11


@dataclass
class LaneFrameRecord:
    """What one frame contributes to the lane-level metrics (everything `compute` needs).

    Attributes:
        conf: (P,) float64 lane confidences (all 1 in score-free mode).
        match: (T, P) int64 GT index matched by each prediction at each threshold, -1 for a FP.
        gt_topology: (G, G) float64 GT adjacency, [i, j] = 1 when lane i continues into lane j.
        pred_topology: (P, P) float64 predicted edge confidences (binary for LaneGraph inputs).
    """

    conf: np.ndarray
    match: np.ndarray
    gt_topology: np.ndarray
    pred_topology: np.ndarray

    @property
    def num_gt(self) -> int:
        """G."""
        return int(self.gt_topology.shape[0])

    @property
    def num_pred(self) -> int:
        """P."""
        return int(self.conf.shape[0])


# ---------------------------------------------------------------------------------------- inputs
def resample_lanes_xy(points: np.ndarray, k: int = NUM_POINTS) -> np.ndarray:
    """Resample lanes to k points equally spaced in 2-D arc length; z (if any) interpolated alike.

    `topogpt.data.scene.geometry.resample_lanes` with the arc sums the metrics always had ("norm_per_line").

    Args:
        points: (M, K0, C) lanes, C = 2 or 3, K0 >= 2.
        k: points per lane wanted.

    Returns:
        (M, k, C) float64; endpoints kept exactly.
    """
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) == 0:
        return np.zeros((0, k, pts.shape[-1]))
    return resample_lanes(pts, k, arc="norm_per_line")


def lane_points_3d(graph: LaneGraph, k: int = NUM_POINTS) -> np.ndarray:
    """(M, k, 3) float64 lane points of a LaneGraph for scoring: z = 0 when the graph has none.

    Lanes that already have k points are used as they are (as the devkit uses submitted points);
    others are resampled in 2-D arc length (`resample_lanes_xy`).
    """
    z = np.zeros(graph.lanes.shape[:2], np.float32) if graph.z is None else graph.z
    pts = np.concatenate([graph.lanes, z[..., None]], axis=-1).astype(np.float64)  # (M, K, 3)
    return pts if graph.num_points == k else resample_lanes_xy(pts, k)


def adjacency_matrix(graph: LaneGraph) -> np.ndarray:
    """(M, M) float64 adjacency of a LaneGraph, [i, j] = 1 for an edge i -> j."""
    return graph.adjacency().astype(np.float64)


# -------------------------------------------------------------------------------------- matching
def greedy_match(dist: np.ndarray, conf: np.ndarray, thresholds: Sequence[float]) -> np.ndarray:
    """Devkit `_tpfp`: each prediction, in descending confidence, takes its single nearest GT if free.

    Not Hungarian: a prediction whose nearest GT is taken (or too far) is a FP, with no second choice.
    Because a taken GT consumes nothing, this is "first visitor wins" among the predictions whose
    nearest GT is within the threshold, computed without a loop over predictions.

    Args:
        dist: (G, P) distances.
        conf: (P,) confidences; ties keep index order.
        thresholds: T distance thresholds (strict `<`).

    Returns:
        (T, P) int64 matched GT index or -1.
    """
    g, p = dist.shape
    if g == 0 or p == 0:
        return np.full((len(thresholds), p), -1, dtype=np.int64)
    flat = np.ascontiguousarray(np.asarray(dist, dtype=np.float64).T).ravel()
    pairs = _PairBatch([0], np.array([g]), np.array([p]), np.zeros(1, np.int64), flat)
    return _greedy_batch(pairs, np.asarray(conf, dtype=np.float64).reshape(p), thresholds)


def _greedy_batch(pairs: _PairBatch, conf: np.ndarray, thresholds: Sequence[float]) -> np.ndarray:
    """`greedy_match` of every frame of a batch at once.

    Args:
        pairs: the batch (every frame has GT and predicted lanes).
        conf: (nP,) confidences of the batch's predictions, frame after frame.
        thresholds: T distance thresholds.

    Returns:
        (T, nP) int64 matched GT index (within its frame) or -1.
    """
    n_pred = int(pairs.num_pred.sum())
    row_gt = np.repeat(pairs.num_gt, pairs.num_pred)  # (nP,) G of each prediction's frame
    local = np.arange(n_pred) - np.repeat(_offsets(pairs.num_pred), pairs.num_pred)  # index within its frame
    row_start = np.repeat(pairs.start, pairs.num_pred) + local * row_gt  # (nP,) its row of distances
    dmin = np.minimum.reduceat(pairs.dist, row_start)  # (nP,) each prediction's nearest GT distance
    n = len(pairs.dist)
    at_min = np.where(pairs.dist == np.repeat(dmin, row_gt), np.arange(n), n)
    didx = np.minimum.reduceat(at_min, row_start) - row_start  # first index on ties, as numpy argmin
    frame = np.repeat(np.arange(len(pairs.frames)), pairs.num_pred)
    order = np.lexsort((-conf, frame))  # visit order: frame by frame, descending confidence, stable
    gid = (np.repeat(_offsets(pairs.num_gt), pairs.num_pred) + didx)[order]  # GT lanes numbered over the batch
    dmin = dmin[order]
    match = np.full((len(thresholds), n_pred), -1, dtype=np.int64)
    for ti, t in enumerate(thresholds):
        ok = np.flatnonzero(dmin < t)  # positions in visit order
        _, first = np.unique(gid[ok], return_index=True)
        won = order[ok[first]]
        match[ti, won] = didx[won]
    return match


def lane_frame_record(
    gt_points: np.ndarray,
    gt_topology: np.ndarray,
    pred_points: np.ndarray,
    pred_topology: np.ndarray,
    pred_conf: np.ndarray | None = None,
    thresholds: Sequence[float] = THRESHOLDS,
    mask_threshold: float | None = None,
) -> LaneFrameRecord:
    """Distances and matchings of one frame (the `update` half); `lane_frame_records` does many at once.

    Args:
        gt_points: (G, K, 3) GT lanes (11 points in OpenLane-V2).
        gt_topology: (G, G) GT adjacency.
        pred_points: (P, K', 3) predicted lanes.
        pred_topology: (P, P) predicted edge confidences.
        pred_conf: (P,) lane confidences; None: score-free (all equal, index order).
        thresholds: matching thresholds, metres.
        mask_threshold: Chamfer mask threshold; default max(thresholds) as the devkit.
    """
    return lane_frame_records(
        [gt_points], [gt_topology], [pred_points], [pred_topology], [pred_conf], thresholds, mask_threshold
    )[0]


def lane_frame_records(
    gt_points: Sequence[np.ndarray],
    gt_topology: Sequence[np.ndarray],
    pred_points: Sequence[np.ndarray],
    pred_topology: Sequence[np.ndarray],
    pred_conf: Sequence[np.ndarray | None] | None = None,
    thresholds: Sequence[float] = THRESHOLDS,
    mask_threshold: float | None = None,
) -> list[LaneFrameRecord]:
    """`lane_frame_record` of many frames, batched (the same records, a fraction of the time per frame).

    Args:
        gt_points, gt_topology, pred_points, pred_topology: per frame, as `lane_frame_record`.
        pred_conf: per frame (P,) confidences or None (score-free); None: every frame score-free.
        thresholds: matching thresholds, metres.
        mask_threshold: Chamfer mask threshold; default max(thresholds) as the devkit.
    """
    gts, preds = _frames_lanes(gt_points, pred_points)
    n = len(gts)
    if not (len(gt_topology) == len(pred_topology) == n) or (pred_conf is not None and len(pred_conf) != n):
        raise ValueError(f"lane_frame_records: {n} frames of lanes but topologies / confidences for other counts")
    confs = [None] * n if pred_conf is None else list(pred_conf)
    confs = [
        np.ones(len(p)) if c is None else np.asarray(c, dtype=np.float64).reshape(len(p))
        for p, c in zip(preds, confs, strict=True)
    ]
    mask_t = max(thresholds) if mask_threshold is None else mask_threshold
    matches = [np.full((len(thresholds), len(p)), -1, dtype=np.int64) for p in preds]
    for pairs in _pair_batches(gts, preds, mask_t, FILL_DISTANCE):
        m = _greedy_batch(pairs, np.concatenate([confs[f] for f in pairs.frames]), thresholds)
        for f, part in zip(pairs.frames, np.split(m, np.cumsum(pairs.num_pred)[:-1], axis=1), strict=True):
            matches[f] = part
    return [
        LaneFrameRecord(
            confs[f],
            matches[f],
            np.asarray(gt_topology[f], dtype=np.float64).reshape(len(gts[f]), len(gts[f])),
            np.asarray(pred_topology[f], dtype=np.float64).reshape(len(preds[f]), len(preds[f])),
        )
        for f in range(n)
    ]


def graph_frame_record(
    pred: LaneGraph, target: LaneGraph, thresholds: Sequence[float] = THRESHOLDS, scored: bool = False
) -> LaneFrameRecord:
    """`lane_frame_record` for a (prediction, target) pair of LaneGraphs."""
    return graph_frame_records([pred], [target], thresholds, scored)[0]


def graph_frame_records(
    preds: Sequence[LaneGraph],
    targets: Sequence[LaneGraph],
    thresholds: Sequence[float] = THRESHOLDS,
    scored: bool = False,
) -> list[LaneFrameRecord]:
    """`lane_frame_records` for (prediction, target) pairs of LaneGraphs."""
    return lane_frame_records(
        [lane_points_3d(t) for t in targets],
        [adjacency_matrix(t) for t in targets],
        [lane_points_3d(p) for p in preds],
        [adjacency_matrix(p) for p in preds],
        [p.scores if scored else None for p in preds],
        thresholds,
    )
