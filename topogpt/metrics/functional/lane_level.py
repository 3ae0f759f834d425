"""Lane-level metrics M-P, M-R, M-T (OpenLane-V2 devkit v2.1 semantics, made score-free) and DET_l.

Definitions: docs/metrics.md, "Lane level". The reference is the OpenLane-V2 devkit
(`openlanev2==2.1.0`, `openlanev2/centerline/evaluation/{distance,evaluate}.py`); the test
`tests/unit/metrics/test_lane_level_devkit.py` checks this module against it.

The work splits in two, so that a stateful metric can keep compact per-frame records and reduce
them across ranks:

- `lane_frame_record` (update, in `lane_matching`; distances in `lane_distances`): distances, greedy
  matching at every threshold; returns a `LaneFrameRecord` of small arrays (matches, confidences, both
  topologies). `lane_frame_records` does many frames at once (the path of `LaneLevelMetrics` and
  `lane_level_metrics`).
- `lane_level_compute` (compute, here): pools records over frames: P@t / R@t, M-P / M-R, M-T (TOP_ll),
  and in scored mode the PR curve over confidence cut-offs, the best-F1 operating point and DET_l.

This module re-exports the public names of both halves.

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

import numpy as np

from topogpt.data.scene.geometry import discrete_frechet  # noqa: F401 (re-exported)
from topogpt.data.scene.lane_graph import LaneGraph
from topogpt.metrics.functional.lane_distances import (  # noqa: F401 (re-exported)
    FILL_DISTANCE,
    THRESHOLDS,
    _frames_lanes,
    _offsets,
    _pair_batches,
    _PairBatch,
    lane_distance_matrices,
    lane_distance_matrix,
)
from topogpt.metrics.functional.lane_matching import (  # noqa: F401 (re-exported)
    NUM_POINTS,
    LaneFrameRecord,
    _greedy_batch,
    adjacency_matrix,
    graph_frame_record,
    graph_frame_records,
    greedy_match,
    lane_frame_record,
    lane_frame_records,
    lane_points_3d,
    resample_lanes_xy,
)

#: An edge confidence above this is a predicted neighbour (devkit THRESHOLD_RELATIONSHIP_CONFIDENCE).
RELATION_THRESHOLD = 0.5
#: Confidence given to unfilled non-edges of the GT-space topology: just above RELATION_THRESHOLD.
FILL_CONFIDENCE = 0.5 + float(np.finfo(np.float32).eps)
_EPS32 = float(np.finfo(np.float32).eps)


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
