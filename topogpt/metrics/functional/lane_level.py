"""Lane-level metrics M-P, M-R, M-T (OpenLane-V2 devkit v2.1 semantics, made score-free) and DET_l.

Definitions: docs/metrics.md, "Lane level". The reference is the OpenLane-V2 devkit
(`openlanev2==2.1.0`, `openlanev2/centerline/evaluation/{distance,evaluate}.py`); the test
`tests/unit/metrics/test_lane_level_devkit.py` checks this module against it.

The work splits in two, so that a stateful metric can keep compact per-frame records and reduce
them across ranks:

- `lane_frame_record` (update): distances, greedy matching at every threshold; returns a
  `LaneFrameRecord` of small arrays (matches, confidences, both topologies). `lane_frame_records`
  does many frames at once (the path of `LaneLevelMetrics` and `lane_level_metrics`).
- `lane_level_compute` (compute): pools records over frames: P@t / R@t, M-P / M-R, M-T (TOP_ll),
  and in scored mode the PR curve over confidence cut-offs, the best-F1 operating point and DET_l.

Speed without changing a value: frames are batched (a few array operations per batch, not per
frame); point distances are computed only for lane pairs whose bounding boxes leave the Chamfer
mask possible (the numbers are those of the devkit's `cdist`); the per-vertex APs of TOP_ll need
no sort (only hits contribute, ranked by counting). Every sum is taken in the order of the earlier
per-frame code, so the results are the same bits (tests/unit/metrics/test_lane_level.py).

Everything is float64 numpy. The devkit keeps tp/fp and per-vertex APs in float32; its values agree
with ours to float32 resolution, and exactly once its float32 is promoted to float64 (see the test).
Ties in every ranking are broken by ascending index (stable sorts); the devkit's `np.argsort` default
(quicksort, SIMD on x86) orders ties machine-dependently.

Shape letters: G GT lanes, P predicted lanes, K points per lane, T thresholds, R rows (vertices).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from topogpt.data.scene.lane_graph import LaneGraph
from topogpt.metrics.functional.lane_distances import (  # noqa: F401 (re-exported)
    FILL_DISTANCE,
    THRESHOLDS,
    _frames_lanes,
    _offsets,
    _pair_batches,
    _PairBatch,
    discrete_frechet,
    lane_distance_matrices,
    lane_distance_matrix,
)

#: Points per lane when scoring (OpenLane-V2 annotations have 11).
NUM_POINTS = 11
#: An edge confidence above this is a predicted neighbour (devkit THRESHOLD_RELATIONSHIP_CONFIDENCE).
RELATION_THRESHOLD = 0.5
#: Confidence given to unfilled non-edges of the GT-space topology: just above RELATION_THRESHOLD.
FILL_CONFIDENCE = 0.5 + float(np.finfo(np.float32).eps)
_EPS32 = float(np.finfo(np.float32).eps)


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

    Args:
        points: (M, K0, C) lanes, C = 2 or 3, K0 >= 2.
        k: points per lane wanted.

    Returns:
        (M, k, C) float64; endpoints kept exactly.
    """
    pts = np.asarray(points, dtype=np.float64)
    m, k0, _ = pts.shape
    if m == 0:
        return np.zeros((0, k, pts.shape[-1]))
    seg = np.linalg.norm(np.diff(pts[..., :2], axis=1), axis=-1)  # (M, K0-1)
    cum = np.concatenate([np.zeros((m, 1)), np.cumsum(seg, axis=1)], axis=1)  # (M, K0)
    target = cum[:, -1:] * np.linspace(0.0, 1.0, k)[None, :]  # (M, k)
    j = (cum[:, None, :] <= target[:, :, None]).sum(-1) - 1  # (M, k)
    j = np.clip(j, 0, k0 - 2)
    c0 = np.take_along_axis(cum, j, axis=1)
    span = np.take_along_axis(cum, j + 1, axis=1) - c0
    w = np.clip(np.divide(target - c0, span, out=np.zeros_like(span), where=span > 0), 0.0, 1.0)[..., None]
    rows = np.arange(m)[:, None]
    out = pts[rows, j] * (1.0 - w) + pts[rows, j + 1] * w  # (M, k, C)
    out[:, 0], out[:, -1] = pts[:, 0], pts[:, -1]
    return out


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


# ------------------------------------------------------------------------------------- topology
#: Most matrix entries (frames x thresholds x 2G x G) scored in one batch of TOP_ll.
ENTRY_BUDGET = 1 << 21


def vertex_average_precision(gt_rows: np.ndarray, conf_rows: np.ndarray) -> np.ndarray:
    """Devkit `_average_precision_per_vertex` for many vertices at once.

    Predicted neighbours are the entries above 0.5, ranked by confidence (ties: ascending index);
    AP = sum_k Precision@k * rel_k / |N_gt|; 1 when both neighbour sets are empty, 0 when one is.
    No sort: only the hits (GT neighbours that are predicted) contribute, and each hit's rank is the
    number of predicted entries ranked before it; the terms are summed in rank order, as the devkit.

    Args:
        gt_rows: (R, N) GT neighbour indicators (nonzero = neighbour).
        conf_rows: (R, N) predicted edge confidences.

    Returns:
        (R,) float64 APs.
    """
    gt = np.asarray(gt_rows) != 0
    conf = np.asarray(conf_rows)
    pred = conf > RELATION_THRESHOLD
    hit = gt & pred
    ri, ji = np.nonzero(hit)  # (H,) the hits
    x = conf[ri, ji][:, None]
    row = conf[ri]  # (H, N)
    before = (row > x) | ((row == x) & (np.arange(conf.shape[1]) < ji[:, None]))  # ranked before the hit
    rank = np.count_nonzero(before, axis=1) + 1  # its position among the predicted entries, 1-based
    hits = np.count_nonzero(before & hit[ri], axis=1) + 1  # hits up to it
    terms = np.zeros(conf.shape)  # Precision@k * rel_k in rank order (zeros elsewhere)
    terms[ri, rank - 1] = hits / rank
    n_gt, n_pred = np.count_nonzero(gt, axis=1), np.count_nonzero(pred, axis=1)
    ap = terms.sum(axis=1) / np.maximum(n_gt, 1)
    return np.where((n_gt == 0) & (n_pred == 0), 1.0, np.where((n_gt == 0) | (n_pred == 0), 0.0, ap))


def topology_vertex_aps(record: LaneFrameRecord, keep: np.ndarray | None = None) -> np.ndarray:
    """All per-vertex APs of TOP_ll for one frame: thresholds x (rows then columns) x GT vertices.

    The (G, G) matrix in GT index space copies pred_topology[p_a, p_b] for every pair of matched GT
    lanes (a, b); the rest is (1 - GT) * (0.5 + float32 eps) (docs/metrics.md lane level 6).

    Args:
        record: the frame.
        keep: optional (P,) bool, predictions kept (scored mode cut-off); the others count as unmatched.

    Returns:
        (T * 2 * G,) float64; empty when the frame has no GT lanes (the devkit skips it).
    """
    return topology_vertex_aps_batch([record], None if keep is None else [keep])[0]


def topology_vertex_aps_batch(
    records: Sequence[LaneFrameRecord], keeps: Sequence[np.ndarray] | None = None
) -> list[np.ndarray]:
    """`topology_vertex_aps` of many frames, batched over the frames with the same G and T."""
    out = [np.zeros(0)] * len(records)
    groups: dict[tuple[int, int], list[int]] = {}
    for i, r in enumerate(records):
        if r.num_gt:
            groups.setdefault((r.num_gt, len(r.match)), []).append(i)
    for (g, n_t), idx in groups.items():
        step = max(1, ENTRY_BUDGET // (n_t * 2 * g * g))
        for lo in range(0, len(idx), step):
            chunk = idx[lo : lo + step]
            aps = _topology_aps_same_size(
                [records[i] for i in chunk], None if keeps is None else [keeps[i] for i in chunk]
            )
            for i, a in zip(chunk, aps, strict=True):
                out[i] = a
    return out


def _topology_aps_same_size(records: list[LaneFrameRecord], keeps: list[np.ndarray] | None) -> np.ndarray:
    """(F, T * 2G) per-vertex APs of frames with the same G and T (rows are the frames)."""
    n, g, n_t = len(records), records[0].num_gt, len(records[0].match)
    a = np.stack([r.gt_topology for r in records])  # (F, G, G)
    c = np.broadcast_to(((1.0 - a) * FILL_CONFIDENCE)[:, None], (n, n_t, g, g)).copy()  # (F, T, G, G)
    num_pred = np.array([r.num_pred for r in records], dtype=np.int64)
    match = np.concatenate([r.match for r in records], axis=1)  # (T, nP)
    ok = match >= 0
    if keeps is not None:
        ok &= np.concatenate(keeps)[None, :]
    # matched[f, t, a]: the prediction (numbered over the batch) matched to GT lane a at t, or -1
    matched = np.full((n, n_t, g), -1, dtype=np.int64)
    frame = np.repeat(np.arange(n), num_pred)
    ti, pj = np.nonzero(ok)
    matched[frame[pj], ti, match[ti, pj]] = pj
    # every ordered pair of GT lanes matched at t gets the predicted confidence of its two predictions
    fa, ta, ga, gb = np.nonzero((matched >= 0)[..., :, None] & (matched >= 0)[..., None, :])
    if len(fa):
        local = np.arange(len(frame)) - np.repeat(_offsets(num_pred), num_pred)  # index within its frame
        row = np.repeat(_offsets(num_pred * num_pred), num_pred) + local * num_pred[frame]  # its topology row
        flat = np.concatenate([r.pred_topology.ravel() for r in records])
        c[fa, ta, ga, gb] = flat[row[matched[fa, ta, ga]] + local[matched[fa, ta, gb]]]
    gt = a != 0
    gt_rows = np.broadcast_to(np.concatenate([gt, gt.transpose(0, 2, 1)], axis=1)[:, None], (n, n_t, 2 * g, g))
    conf_rows = np.concatenate([c, c.transpose(0, 1, 3, 2)], axis=2)  # (F, T, 2G, G): rows, then columns
    return vertex_average_precision(gt_rows.reshape(-1, g), conf_rows.reshape(-1, g)).reshape(n, -1)


# --------------------------------------------------------------------------------------- compute
def _ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    """num / den with 0 where den == 0 (the devkit's division by max(den, eps))."""
    return np.divide(num, den, out=np.zeros(np.broadcast(num, den).shape), where=den > 0)


def _mean_aps(aps: Sequence[np.ndarray]) -> float:
    """Plain mean of every per-vertex AP of every frame, in frame order (0 if none)."""
    flat = np.concatenate(aps) if len(aps) else np.zeros(0)
    return float(flat.mean()) if len(flat) else 0.0


def _interpolated_ap(tp: np.ndarray, num_gt: int) -> float:
    """Devkit `_AP` + `_pr_curve` on ranked tp flags: 11-point interpolated AP.

    Recall is rounded to float32 before the comparison with the 11 recall levels, as the devkit's
    float32 tp arrays do (so a recall of exactly 0.3 counts at the 0.30000000000000004 level).
    """
    if len(tp) == 0 and num_gt == 0:
        return 1.0
    tps = np.cumsum(tp)
    recalls = (tps / max(num_gt, _EPS32)).astype(np.float32)
    precisions = tps / np.arange(1, len(tp) + 1)
    ap = 0.0
    for level in np.arange(0, 1 + 1e-3, 0.1):
        sel = precisions[recalls >= level]
        ap += sel.max() if sel.size else 0.0
    return ap / 11


def lane_level_compute(
    records: Sequence[LaneFrameRecord], thresholds: Sequence[float] = THRESHOLDS, scored: bool = False
) -> dict[str, float | np.ndarray]:
    """Pool frame records into the metrics (the `compute` half).

    Score-free: M-P = mean_t sum TP / sum #pred, M-R = mean_t sum TP / sum #GT (micro over frames),
    M-T = mean of every per-vertex AP over vertices, directions, frames and thresholds (0 if none).
    Scored: the same at every confidence cut-off (all frames ranked together) gives a PR curve; the
    metrics are reported at the cut-off with the best F1 = 2 M-P M-R / (M-P + M-R) (highest cut-off on
    ties), plus `DET_l` (devkit 11-point AP, mean over t), `TOP_ll` (devkit: M-T over every
    prediction, no cut-off), `F1`, `cutoff` and `PR-curve` ((C, 3): cut-off, M-P, M-R).

    Returns:
        dict with `M-P`, `M-R`, `M-T`, `P@t`, `R@t` for every t (fractions), and the scored-mode keys.
    """
    n_t = len(thresholds)
    num_gt = sum(r.num_gt for r in records)
    conf = np.concatenate([r.conf for r in records]) if records else np.zeros(0)
    tp = np.concatenate([r.match >= 0 for r in records], axis=1) if records else np.zeros((n_t, 0), bool)  # (T, N)
    out: dict[str, float | np.ndarray] = {}
    keeps = None
    if not scored:
        tp_t, n_pred = tp.sum(axis=1).astype(np.float64), float(len(conf))
        p_t, r_t = _ratio(tp_t, np.full(n_t, n_pred)), _ratio(tp_t, np.full(n_t, float(num_gt)))
    else:
        order = np.argsort(-conf, kind="stable")
        cum = np.cumsum(tp[:, order], axis=1).astype(np.float64)  # (T, N)
        c_sorted = conf[order]
        last = np.flatnonzero(np.append(c_sorted[1:] != c_sorted[:-1], len(c_sorted) > 0))  # end of tie groups
        k = (last + 1).astype(np.float64)
        p_curve = (cum[:, last] / k).mean(axis=0)  # (C,)
        r_curve = _ratio(cum[:, last], np.full_like(cum[:, last], float(num_gt))).mean(axis=0)
        f1 = _ratio(2 * p_curve * r_curve, p_curve + r_curve)
        cutoffs = c_sorted[last]
        if len(last):
            best = int(np.argmax(f1))
            cut = cutoffs[best]
            p_t, r_t = cum[:, last[best]] / k[best], _ratio(cum[:, last[best]], np.full(n_t, float(num_gt)))
            keeps = [r.conf >= cut for r in records]
            out.update(F1=float(f1[best]), cutoff=float(cut))
        else:
            p_t, r_t = np.zeros(n_t), np.zeros(n_t)
            out.update(F1=0.0, cutoff=float("nan"))
        out["PR-curve"] = np.stack([cutoffs, p_curve, r_curve], axis=1)
        out["DET_l"] = float(np.mean([_interpolated_ap(tp[ti, order], num_gt) for ti in range(n_t)]))
    aps = topology_vertex_aps_batch(records)  # every prediction, no cut-off
    if keeps is not None:
        out["TOP_ll"] = _mean_aps(aps)  # the devkit's
        cut = [i for i, keep in enumerate(keeps) if not keep.all()]  # only these frames change at the cut-off
        aps = list(aps)
        for i, a in zip(
            cut, topology_vertex_aps_batch([records[i] for i in cut], [keeps[i] for i in cut]), strict=True
        ):
            aps[i] = a
    elif scored:
        out["TOP_ll"] = _mean_aps(aps)
    out["M-P"], out["M-R"] = float(p_t.mean()), float(r_t.mean())
    out["M-T"] = _mean_aps(aps)
    for ti, t in enumerate(thresholds):
        out[f"P@{t}"], out[f"R@{t}"] = float(p_t[ti]), float(r_t[ti])
    return out


def resolve_scored(preds: Sequence[LaneGraph], scored: bool | None) -> bool:
    """Scored mode: explicit, or (None) when every prediction carries per-lane scores."""
    have = [p.scores is not None for p in preds]
    if scored is None:
        if any(have) and not all(have):
            raise ValueError("lane_level_metrics: some predictions carry scores and some do not; pass scored=")
        return bool(have) and all(have)
    if scored and not all(have):
        raise ValueError("lane_level_metrics: scored=True needs `scores` on every predicted LaneGraph")
    return scored


def check_pairs(preds: Sequence[LaneGraph], targets: Sequence[LaneGraph], where: str) -> None:
    """Same number of predictions and targets, all LaneGraphs."""
    if len(preds) != len(targets):
        raise ValueError(f"{where}: got {len(preds)} predictions and {len(targets)} targets")
    for g in (*preds, *targets):
        if not isinstance(g, LaneGraph):
            raise ValueError(f"{where}: expected LaneGraph items, got {type(g).__name__}")


def lane_level_metrics(
    preds: Sequence[LaneGraph],
    targets: Sequence[LaneGraph],
    thresholds: Sequence[float] = THRESHOLDS,
    scored: bool | None = None,
) -> dict[str, float | np.ndarray]:
    """Lane-level M-P, M-R, M-T (and P@t, R@t) over lists of frames, as `LaneLevelMetrics`.

    Args:
        preds: predicted LaneGraphs (z optional -> 0; `scores` optional -> score-free mode).
        targets: GT LaneGraphs, one per prediction.
        thresholds: Frechet thresholds, metres.
        scored: use the lane scores (PR curve, best-F1 operating point, DET_l); None: when all have scores.

    Returns:
        See `lane_level_compute`.
    """
    check_pairs(preds, targets, "lane_level_metrics")
    use_scores = resolve_scored(preds, scored)
    records = graph_frame_records(preds, targets, thresholds, use_scores)
    return lane_level_compute(records, thresholds, use_scores)
