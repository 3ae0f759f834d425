"""Lane-level metrics M-P, M-R, M-T (OpenLane-V2 devkit v2.1 semantics, made score-free) and DET_l.

Definitions: docs/metrics.md, "Lane level". The reference is the OpenLane-V2 devkit
(`openlanev2==2.1.0`, `openlanev2/centerline/evaluation/{distance,evaluate}.py`); the test
`tests/unit/metrics/test_lane_level_devkit.py` checks this module against it.

The work splits in two, so that a stateful metric can keep compact per-frame records and reduce
them across ranks:

- `lane_frame_record` (update): distances, greedy matching at every threshold; returns a
  `LaneFrameRecord` of small arrays (matches, confidences, both topologies).
- `lane_level_compute` (compute): pools records over frames: P@t / R@t, M-P / M-R, M-T (TOP_ll),
  and in scored mode the PR curve over confidence cut-offs, the best-F1 operating point and DET_l.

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
from scipy.spatial.distance import cdist

from topogpt.data.lane_graph import LaneGraph

#: Distance thresholds of the matching, metres (devkit THRESHOLDS_FRECHET).
THRESHOLDS: tuple[float, ...] = (1.0, 2.0, 3.0)
#: Points per lane when scoring (OpenLane-V2 annotations have 11).
NUM_POINTS = 11
#: Distance given to pairs the Chamfer mask rules out (devkit `pairwise`).
FILL_DISTANCE = 1024.0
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


# ------------------------------------------------------------------------------------- distances
def lane_distance_matrix(
    gt: np.ndarray, pred: np.ndarray, mask_threshold: float = THRESHOLDS[-1], fill: float = FILL_DISTANCE
) -> np.ndarray:
    """Relaxed, Chamfer-masked discrete Frechet distances between GT and predicted lanes (devkit `pairwise`).

    Rules (docs/metrics.md lane level 1-3): f_g = max(0.5, 1 - 0.005 * min_k |gt_g[k]|); Chamfer (GT's last
    point dropped when it equals its first) times f_g masks the pairs; masked pairs get the Frechet
    distance times f_g, the others `fill`.

    Args:
        gt: (G, Kg, C) GT lanes.
        pred: (P, Kp, C) predicted lanes.
        mask_threshold: relaxed Chamfer distance below which a pair gets a Frechet value.
        fill: distance of the other pairs.

    Returns:
        (G, P) float64 distances.
    """
    gt = np.asarray(gt, dtype=np.float64)
    pred = np.asarray(pred, dtype=np.float64)
    g, p = len(gt), len(pred)
    out = np.full((g, p), fill, dtype=np.float64)
    if g == 0 or p == 0:
        return out
    relax = np.maximum(0.5, 1.0 - 5e-3 * np.sqrt((gt**2).sum(-1)).min(axis=1))  # (G,)
    kg, kp = gt.shape[1], pred.shape[1]
    # One cdist over all points: the very numbers the devkit's per-pair cdist calls produce.
    d = cdist(gt.reshape(g * kg, -1), pred.reshape(p * kp, -1)).reshape(g, kg, p, kp)  # (G, Kg, P, Kp)
    closed = (gt[:, 0] == gt[:, -1]).all(axis=-1)  # (G,)
    n_valid = kg - closed.astype(np.int64)  # (G,)
    # Minima over the short point axes as elementwise minima of slices (much faster than reduce).
    to_gt = _min_over(d, axis=1)  # (G, P, Kp): each pred point to its nearest GT point
    if closed.any():
        to_gt[closed] = _min_over(d[closed, :-1], axis=1)
    to_pred = _min_over(d, axis=3)  # (G, Kg, P): each GT point to its nearest pred point
    to_pred[closed, -1] = 0.0
    chamfer = (to_gt.mean(axis=2) + to_pred.sum(axis=1) / n_valid[:, None]) / 2  # (G, P)
    gi, pi = np.nonzero(chamfer * relax[:, None] < mask_threshold)
    if len(gi):
        # Frechet of (pred, gt) as the devkit's similaritymeasures call; the value is symmetric anyway.
        pair_d = d[gi, :, pi, :].transpose(0, 2, 1)  # (Q, Kp, Kg)
        out[gi, pi] = discrete_frechet(pair_d) * relax[gi]
    return out


def _min_over(a: np.ndarray, axis: int) -> np.ndarray:
    """a.min(axis) for a short axis, as a running np.minimum over its slices (same values)."""
    a = np.moveaxis(a, axis, 0)
    out = a[0].copy()
    for k in range(1, len(a)):
        np.minimum(out, a[k], out=out)
    return out


def discrete_frechet(dist: np.ndarray) -> np.ndarray:
    """Discrete Frechet distance (Eiter-Mannila) from point distances, vectorised over pairs.

    The recursion ca[i, j] = max(min(ca[i-1, j], ca[i, j-1], ca[i-1, j-1]), d[i, j]) runs over the
    K1 + K2 - 1 anti-diagonals, stored skewed (diagonal s holds entries i = 0..K1-1, j = s - i, inf
    outside the table), so each step is three shifted slices; values are those of the plain recursion.

    Args:
        dist: (Q, K1, K2) point distances.

    Returns:
        (Q,) distances.
    """
    q, k1, k2 = dist.shape
    if q == 0:
        return np.zeros(0)
    n_diag = k1 + k2 - 1
    i = np.arange(k1)
    j = np.arange(n_diag)[:, None] - i[None, :]  # (S, K1)
    ok = (j >= 0) & (j < k2)
    skew = np.where(ok[None], dist[:, i[None, :], np.clip(j, 0, k2 - 1)], np.inf)  # (Q, S, K1), inf off-table
    # Buffers hold a diagonal in columns 1..K1 and inf in column 0, so "index i - 1" is a view.
    prev2 = np.full((q, k1 + 1), np.inf)  # diagonal s-2
    prev = np.full((q, k1 + 1), np.inf)  # diagonal s-1
    prev[:, 1] = dist[:, 0, 0]
    cur = np.full((q, k1 + 1), np.inf)
    for s in range(1, n_diag):
        # min over (i-1, j) = prev[i-1], (i, j-1) = prev[i], (i-1, j-1) = prev2[i-1]; then max with d
        np.minimum(prev[:, :-1], prev[:, 1:], out=cur[:, 1:])
        np.minimum(cur[:, 1:], prev2[:, :-1], out=cur[:, 1:])
        np.maximum(cur[:, 1:], skew[:, s], out=cur[:, 1:])  # off-table entries: max(., inf) = inf
        prev2, prev, cur = prev, cur, prev2
    return prev[:, k1].copy()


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
    match = np.full((len(thresholds), p), -1, dtype=np.int64)
    if g == 0 or p == 0:
        return match
    order = np.argsort(-np.asarray(conf, dtype=np.float64), kind="stable")  # (P,)
    dmin = dist.min(axis=0)[order]
    didx = dist.argmin(axis=0)[order]  # first index on ties, as numpy argmin
    for ti, t in enumerate(thresholds):
        ok = np.flatnonzero(dmin < t)  # positions in visit order
        _, first = np.unique(didx[ok], return_index=True)
        won = ok[first]
        match[ti, order[won]] = didx[won]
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
    """Distances and matchings of one frame (the `update` half).

    Args:
        gt_points: (G, K, 3) GT lanes (11 points in OpenLane-V2).
        gt_topology: (G, G) GT adjacency.
        pred_points: (P, K', 3) predicted lanes.
        pred_topology: (P, P) predicted edge confidences.
        pred_conf: (P,) lane confidences; None: score-free (all equal, index order).
        thresholds: matching thresholds, metres.
        mask_threshold: Chamfer mask threshold; default max(thresholds) as the devkit.
    """
    gt_points = np.asarray(gt_points, dtype=np.float64)
    pred_points = np.asarray(pred_points, dtype=np.float64)
    g, p = len(gt_points), len(pred_points)
    gt_topology = np.asarray(gt_topology, dtype=np.float64).reshape(g, g)
    pred_topology = np.asarray(pred_topology, dtype=np.float64).reshape(p, p)
    conf = np.ones(p) if pred_conf is None else np.asarray(pred_conf, dtype=np.float64).reshape(p)
    mask_t = max(thresholds) if mask_threshold is None else mask_threshold
    dist = lane_distance_matrix(gt_points, pred_points, mask_threshold=mask_t)
    return LaneFrameRecord(conf, greedy_match(dist, conf, thresholds), gt_topology, pred_topology)


def graph_frame_record(
    pred: LaneGraph, target: LaneGraph, thresholds: Sequence[float] = THRESHOLDS, scored: bool = False
) -> LaneFrameRecord:
    """`lane_frame_record` for a (prediction, target) pair of LaneGraphs."""
    conf = pred.scores if scored else None
    return lane_frame_record(
        lane_points_3d(target), adjacency_matrix(target), lane_points_3d(pred), adjacency_matrix(pred), conf, thresholds
    )


# ------------------------------------------------------------------------------------- topology
def vertex_average_precision(gt_rows: np.ndarray, conf_rows: np.ndarray) -> np.ndarray:
    """Devkit `_average_precision_per_vertex` for many vertices at once.

    Predicted neighbours are the entries above 0.5, ranked by confidence (ties: ascending index);
    AP = sum_k Precision@k * rel_k / |N_gt|; 1 when both neighbour sets are empty, 0 when one is.

    Args:
        gt_rows: (R, N) GT neighbour indicators (nonzero = neighbour).
        conf_rows: (R, N) predicted edge confidences.

    Returns:
        (R,) float64 APs.
    """
    gt = np.asarray(gt_rows) != 0
    pred = conf_rows > RELATION_THRESHOLD
    order = np.argsort(-conf_rows, axis=1, kind="stable")  # predicted entries form the prefix
    pred_s = np.take_along_axis(pred, order, axis=1)
    rel = np.take_along_axis(gt, order, axis=1) & pred_s
    precision = np.cumsum(rel, axis=1) / np.maximum(np.cumsum(pred_s, axis=1), 1)
    n_gt, n_pred = gt.sum(axis=1), pred.sum(axis=1)
    ap = (precision * rel).sum(axis=1) / np.maximum(n_gt, 1)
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
    g = record.num_gt
    if g == 0:
        return np.zeros(0)
    a = record.gt_topology
    match = record.match  # (T, P)
    ok = match >= 0 if keep is None else (match >= 0) & keep[None, :]
    n_t = len(match)
    c = np.broadcast_to((1.0 - a) * FILL_CONFIDENCE, (n_t, g, g)).copy()  # (T, G, G)
    for t in range(n_t):  # every ordered pair of lanes matched at threshold t (a loop over 3 thresholds)
        (pi,) = np.nonzero(ok[t])
        if len(pi):
            gi = match[t, pi]
            c[t][np.ix_(gi, gi)] = record.pred_topology[np.ix_(pi, pi)]
    gt_rows = np.concatenate([np.broadcast_to(a, (n_t, g, g)), np.broadcast_to(a.T, (n_t, g, g))], axis=1)
    conf_rows = np.concatenate([c, c.transpose(0, 2, 1)], axis=1)  # (T, 2G, G): rows, then columns
    return vertex_average_precision(gt_rows.reshape(-1, g), conf_rows.reshape(-1, g))


# --------------------------------------------------------------------------------------- compute
def _ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    """num / den with 0 where den == 0 (the devkit's division by max(den, eps))."""
    return np.divide(num, den, out=np.zeros(np.broadcast(num, den).shape), where=den > 0)


def _mean_topology(records: Sequence[LaneFrameRecord], keeps: Sequence[np.ndarray] | None = None) -> float:
    aps = [
        topology_vertex_aps(r, None if keeps is None else k)
        for r, k in zip(records, keeps or [None] * len(records), strict=False)
    ]
    flat = np.concatenate(aps) if aps else np.zeros(0)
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
        out["TOP_ll"] = _mean_topology(records)  # the devkit's: every prediction, no cut-off
    out["M-P"], out["M-R"] = float(p_t.mean()), float(r_t.mean())
    out["M-T"] = _mean_topology(records, keeps)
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
    records = [graph_frame_record(p, t, thresholds, use_scores) for p, t in zip(preds, targets, strict=False)]
    return lane_level_compute(records, thresholds, use_scores)
