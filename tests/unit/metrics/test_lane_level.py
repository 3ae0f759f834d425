"""Hand-computed cases for every lane-level rule of docs/metrics.md, and the metric class contract."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch

from topogpt.data.scene.lane_graph import LaneGraph
from topogpt.metrics import LaneLevelMetrics
from topogpt.metrics.functional import lane_level_metrics
from topogpt.metrics.functional.lane_level import (
    FILL_CONFIDENCE,
    LaneFrameRecord,
    discrete_frechet,
    greedy_match,
    lane_distance_matrices,
    lane_distance_matrix,
    lane_frame_record,
    lane_frame_records,
    topology_vertex_aps,
    topology_vertex_aps_batch,
    vertex_average_precision,
)


def straight(x0, x1, y, k=11, z=0.0):
    """(k, 3) straight lane along x at height y."""
    x = np.linspace(x0, x1, k)
    return np.stack([x, np.full(k, y), np.full(k, z)], axis=1)


def graph(lanes, edges=(), scores=None):
    lanes = np.asarray(lanes, dtype=np.float64)
    return LaneGraph(lanes[..., :2], list(edges) or None, z=lanes[..., 2], scores=scores)


def test_relaxation_factor():
    # f = max(0.5, 1 - 0.005 d): a 1.5 m offset counts 1.5 m at the ego, 0.75 m from 100 m away on
    gt = np.stack([straight(0, 20, 0.0), straight(100, 120, 0.0), straight(150, 170, 0.0)])
    pred = gt + np.array([0.0, 1.5, 0.0])
    d = lane_distance_matrix(gt, pred)
    assert d[0, 0] == pytest.approx(1.5)  # d_g = 0 -> f = 1
    assert d[1, 1] == pytest.approx(1.5 * 0.5)  # d_g = 100 -> f = 0.5
    assert d[2, 2] == pytest.approx(1.5 * 0.5)  # floor at 0.5
    out = lane_level_metrics([graph(pred[:2])], [graph(gt[:2])], thresholds=(1.0,))
    assert out["R@1.0"] == 0.5  # only the far lane is within 1 m after relaxation


def test_chamfer_mask_and_fill():
    gt = straight(0, 20, 0.0)[None]
    near = straight(0, 20, 2.9)[None]  # Chamfer 2.9 < 3 -> Frechet value
    far = straight(0, 20, 3.1)[None]  # Chamfer 3.1 >= 3 -> fill 1024
    assert lane_distance_matrix(gt, near)[0, 0] == pytest.approx(2.9)
    assert lane_distance_matrix(gt, far)[0, 0] == 1024.0
    # Frechet alone would be small where the Chamfer mask already rules a pair out: mask_threshold decides
    assert lane_distance_matrix(gt, far, mask_threshold=4.0)[0, 0] == pytest.approx(3.1)


def test_chamfer_drops_closing_point_of_closed_gt():
    t = np.linspace(0, 2 * np.pi, 11)
    ring = np.stack([20 + 5 * np.cos(t), 5 * np.sin(t), np.zeros(11)], axis=1)
    ring[-1] = ring[0]  # closed: last point == first
    pred = ring[:6] + np.array([0.0, 0.0, 0.0])  # half the ring
    d = np.linalg.norm(ring[:-1, None] - pred[None], axis=-1)  # GT's last point dropped
    chamfer = (d.min(0).mean() + d.min(1).mean()) / 2
    relax = max(0.5, 1 - 0.005 * np.linalg.norm(ring, axis=1).min())
    # the pair is kept exactly when the relaxed Chamfer is below the mask threshold
    assert lane_distance_matrix(ring[None], pred[None], mask_threshold=chamfer * relax + 1e-9)[0, 0] < 1024
    assert lane_distance_matrix(ring[None], pred[None], mask_threshold=chamfer * relax - 1e-9)[0, 0] == 1024


def test_frechet_direction_matters_and_recursion():
    gt = straight(0, 20, 0.0)[None]
    rev = gt[:, ::-1].copy()
    assert lane_distance_matrix(gt, rev)[0, 0] == pytest.approx(20.0)  # start meets end
    # Eiter-Mannila on a 2 x 3 table: max(min(...)) by hand
    d = np.array([[[1.0, 5.0, 2.0], [4.0, 0.5, 3.0]]])
    # ca: [[1, 5, 5], [4, 1, 3]] -> 3
    assert discrete_frechet(d)[0] == 3.0


def test_greedy_nearest_gt_not_hungarian():
    # GT A (y=0) and B (y=1.8). p0 at y=0.2 is nearest A; p1 at y=0.85 is nearest A too (0.85 < 0.95)
    # but within every threshold of B. Greedy: p1 has no second choice -> FP; Hungarian would take B.
    gt = np.stack([straight(0, 20, 0.0), straight(0, 20, 1.8)])
    pred = np.stack([straight(0, 20, 0.2), straight(0, 20, 0.85)])
    rec = lane_frame_record(gt, np.zeros((2, 2)), pred, np.zeros((2, 2)))
    np.testing.assert_array_equal(rec.match, [[0, -1], [0, -1], [0, -1]])
    # score-free order is index order: p1 first now takes A, and p0 is the FP
    rec = lane_frame_record(gt, np.zeros((2, 2)), pred[::-1], np.zeros((2, 2)))
    np.testing.assert_array_equal(rec.match[0], [0, -1])
    # confidences order the visit
    rec = lane_frame_record(gt, np.zeros((2, 2)), pred, np.zeros((2, 2)), pred_conf=np.array([0.1, 0.9]))
    np.testing.assert_array_equal(rec.match[0], [-1, 0])
    out = lane_level_metrics([graph(pred)], [graph(gt)])
    assert out["M-P"] == 0.5 and out["M-R"] == 0.5


def test_threshold_is_strict_and_per_threshold():
    gt = straight(0, 20, 0.0)[None]
    pred = straight(0, 20, 1.5)[None]  # Frechet 1.5
    out = lane_level_metrics([graph(pred)], [graph(gt)])
    assert (out["P@1.0"], out["P@2.0"], out["P@3.0"]) == (0.0, 1.0, 1.0)
    assert out["M-P"] == pytest.approx(2 / 3)
    exact = straight(0, 20, 2.0)[None]  # Frechet exactly 2.0: not < 2
    assert lane_level_metrics([graph(exact)], [graph(gt)])["P@2.0"] == 0.0


def four_lanes_two_chains():
    lanes = np.stack([straight(0, 10, 0.0), straight(10, 20, 0.0), straight(0, 10, 3.5), straight(10, 20, 3.5)])
    return lanes, [(0, 1), (2, 3)]


def test_four_lanes_one_missing_gives_075_and_025():
    lanes, edges = four_lanes_two_chains()
    gt = graph(lanes, edges)
    pred = graph(lanes[:3], [(0, 1)])  # perfect, lane 3 missing
    out = lane_level_metrics([pred], [gt])
    assert out["M-R"] == pytest.approx(0.75)
    assert out["M-P"] == pytest.approx(1.0)
    assert out["M-T"] == pytest.approx(0.25)
    assert lane_level_metrics([gt], [gt])["M-T"] == pytest.approx(1.0)


def test_top_ll_fill_values_by_hand():
    # GT chain 0 -> 1 -> 2; prediction matched 0 -> p1, 1 -> p0; GT 2 unmatched; predicted edge p1 -> p0.
    a = np.array([[0, 1, 0], [0, 0, 1], [0, 0, 0]], dtype=float)
    rec = LaneFrameRecord(np.ones(2), np.array([[1, 0]]), a, np.array([[0.0, 0.0], [1.0, 0.0]]))
    aps = topology_vertex_aps(rec)  # rows 0, 1, 2 then columns 0, 1, 2
    # filled matrix: [0,1] block copied from the prediction; the rest (1 - GT) * (0.5 + eps)
    c = np.array([[0.0, 1.0, FILL_CONFIDENCE], [0.0, 0.0, 0.0], [FILL_CONFIDENCE] * 3])
    np.testing.assert_allclose(
        aps, np.concatenate([vertex_average_precision(a, c), vertex_average_precision(a.T, c.T)])
    )
    # row 0: GT {1}; predicted {1 (1.0), 2 (0.5+eps)} -> AP 1
    # row 1: GT {2}; the GT edge is unfilled -> 0 -> nothing predicted -> 0
    # row 2: GT {}; three fill entries predicted -> 0
    # col 0: GT {}; (2, 0) filled 0.5+eps -> 0 ; col 1: GT {0}; predicted {0, 2} -> AP 1
    # col 2: GT {1}; (0, 2) and (2, 2) fill, (1, 2) unfilled GT edge -> 0: predicted {0, 2} both wrong -> 0
    np.testing.assert_allclose(aps, [1, 0, 0, 0, 1, 0])


def test_vertex_ap_ranking_and_empty_rules():
    gt = np.array([[0, 1, 1, 0], [0, 0, 0, 0], [0, 0, 0, 0], [1, 0, 0, 0]])
    conf = np.array([[0.9, 0.9, 0.6, 0.0], [0.0, 0.0, 0.0, 0.0], [0.7, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]])
    ap = vertex_average_precision(gt, conf)
    # row 0: ranked 0 (FP, tie broken by index), 1 (TP, P@2 = 1/2), 2 (TP, P@3 = 2/3) -> (1/2 + 2/3) / 2
    assert ap[0] == pytest.approx((1 / 2 + 2 / 3) / 2)
    assert ap[1] == 1.0  # both empty
    assert ap[2] == 0.0  # predicted but no GT neighbour
    assert ap[3] == 0.0  # GT neighbour but nothing predicted


def test_nan_and_zero_rules():
    lanes, edges = four_lanes_two_chains()
    gt = graph(lanes, edges)
    empty = LaneGraph.empty(k=11)
    none_pred = lane_level_metrics([empty], [gt])
    assert (none_pred["M-P"], none_pred["M-R"], none_pred["M-T"]) == (0.0, 0.0, 0.0)
    no_gt = lane_level_metrics([gt], [empty])
    assert (no_gt["M-P"], no_gt["M-R"], no_gt["M-T"]) == (0.0, 0.0, 0.0)  # no GT vertex: M-T 0 (none)
    nothing = lane_level_metrics([empty], [empty])
    assert all(nothing[k] == 0.0 for k in ("M-P", "M-R", "M-T"))
    scored = lane_level_metrics([empty.replace(scores=np.zeros(0))], [empty], scored=True)
    assert scored["DET_l"] == 1.0  # devkit: no prediction and no GT -> AP 1


def test_scored_mode_pr_curve_best_f1_and_det_l():
    gt = graph(np.stack([straight(0, 20, 0.0), straight(0, 20, 7.0)]))
    pred = graph(
        np.stack([straight(0, 20, 0.1), straight(0, 20, 30.0), straight(0, 20, 7.1)]), scores=np.array([0.9, 0.8, 0.7])
    )
    out = lane_level_metrics([pred], [gt])
    # cut-offs 0.9: P 1, R 1/2, F1 2/3; 0.8: P 1/2, R 1/2; 0.7: P 2/3, R 1, F1 0.8 -> best 0.7
    np.testing.assert_allclose(out["PR-curve"], [[0.9, 1, 0.5], [0.8, 0.5, 0.5], [0.7, 2 / 3, 1]])
    assert out["cutoff"] == pytest.approx(0.7) and out["F1"] == pytest.approx(0.8)
    assert out["M-P"] == pytest.approx(2 / 3) and out["M-R"] == 1.0
    # 11-point AP: recall levels 0..0.5 see precision 1, levels 0.6..1.0 see 2/3
    assert out["DET_l"] == pytest.approx((6 + 5 * 2 / 3) / 11)


def test_lanes_resampled_in_2d_arc_length_and_z_defaults_to_zero():
    gt = graph(straight(0, 20, 0.0)[None])
    x = np.array([0.0, 1.0, 2.0, 20.0])  # 4 uneven points -> resampled to 11 equally spaced
    pred = LaneGraph(np.stack([x, np.zeros(4)], axis=1)[None])
    out = lane_level_metrics([pred], [gt])
    assert out["P@1.0"] == 1.0


def test_inputs_are_validated():
    g = graph(straight(0, 20, 0.0)[None])
    with pytest.raises(ValueError, match="2 predictions and 1 targets"):
        lane_level_metrics([g, g], [g])
    with pytest.raises(ValueError, match="scores"):
        lane_level_metrics([g.replace(scores=np.ones(1)), g], [g, g])
    with pytest.raises(ValueError, match="thresholds"):
        LaneLevelMetrics(thresholds=(0.0,))


@pytest.fixture()
def frames_pairs():
    import metric_frames

    pairs = metric_frames.make_pairs(seed=3, n=6)
    return [metric_frames.to_graph(pl, pt) for _, _, pl, pt in pairs], [
        metric_frames.to_graph(gl, gt) for gl, gt, _, _ in pairs
    ]


@pytest.mark.parametrize("scored", [False, True])
def test_class_matches_functional_forward_pickle_clone_reset(frames_pairs, scored):
    preds, targets = frames_pairs
    if scored:
        rng = np.random.default_rng(0)
        preds = [p.replace(scores=rng.random(p.num_lanes)) for p in preds]
    ref = lane_level_metrics(preds, targets)
    m = LaneLevelMetrics()
    batch = m(preds[:2], targets[:2])  # forward: this batch only
    assert float(batch["M-R"]) == pytest.approx(lane_level_metrics(preds[:2], targets[:2])["M-R"], abs=1e-12)
    m.update(preds[2:], targets[2:])
    out = m.compute()
    for k, v in ref.items():
        np.testing.assert_allclose(out[k].numpy(), v, atol=1e-12)
    m2 = pickle.loads(pickle.dumps(m))
    assert float(m2.compute()["M-T"]) == pytest.approx(ref["M-T"], abs=1e-12)
    m3 = m.clone()
    m3.update(preds[:1], targets[:1])
    assert float(m.compute()["M-T"]) == pytest.approx(ref["M-T"], abs=1e-12)
    m.reset()
    m.update(preds[:1], targets[:1])
    assert float(m.compute()["M-R"]) == pytest.approx(lane_level_metrics(preds[:1], targets[:1])["M-R"], abs=1e-12)
    assert all(isinstance(v, torch.Tensor) for v in out.values())


@pytest.mark.parametrize("k1,k2", [(11, 11), (3, 7), (7, 3), (1, 4), (4, 1), (2, 2)])
def test_skewed_frechet_equals_plain_recursion(k1, k2):
    from topogpt.data.scene.geometry import frechet_distance

    rng = np.random.default_rng(k1 * 10 + k2)
    a, b = rng.normal(size=(30, k1, 3)), rng.normal(size=(30, k2, 3))
    d = np.linalg.norm(a[:, :, None] - b[:, None], axis=-1)
    np.testing.assert_array_equal(discrete_frechet(d), frechet_distance(a, b, dist=d))


# ------------------------------------------------------------------ the fast paths give the same numbers
def _plain_distance_matrix(gt, pred, mask_threshold=3.0, fill=1024.0):
    """The devkit's `pairwise` written plainly, pair by pair (reference for the pruned, batched code)."""
    from scipy.spatial.distance import cdist

    out = np.full((len(gt), len(pred)), fill)
    for i, g in enumerate(gt):
        relax = max(0.5, 1 - 5e-3 * np.sqrt((g**2).sum(-1)).min())
        g_chamfer = g[:-1] if (g[0] == g[-1]).all() else g
        for j, p in enumerate(pred):
            d = cdist(p, g_chamfer)
            if (d.min(-1).mean() + d.min(0).mean()) / 2 * relax < mask_threshold:
                out[i, j] = discrete_frechet(cdist(p, g)[None])[0] * relax
    return out


def _mixed_frames():
    """Random frames plus the awkward ones: empty GT, empty prediction, 13-point predictions, a closed GT lane."""
    import metric_frames

    pairs = metric_frames.make_pairs(seed=11, n=10)
    t = np.linspace(0, 2 * np.pi, 11)
    ring = np.stack([20 + 5 * np.cos(t), 5 * np.sin(t), np.zeros(11)], axis=1)
    ring[-1] = ring[0]
    lanes = np.stack([ring, straight(0, 20, 0.0), straight(0, 20, 3.5)])
    pairs.append((lanes, np.eye(3, k=1), lanes[[1, 0, 2]] + 0.4, np.zeros((3, 3))))
    pairs.append((lanes[:0], np.zeros((0, 0)), lanes, np.zeros((3, 3))))
    pairs.append((lanes, np.eye(3, k=1), lanes[:0], np.zeros((0, 0))))
    gl, gt, pl, pt = pairs[0]
    pairs.append((gl, gt, metric_frames.resample_lanes_xy(pl, 13), pt))
    rng = np.random.default_rng(0)
    confs = [np.round(rng.random(len(pl)), 1) for _, _, pl, _ in pairs]  # ties across and within frames
    return pairs, confs


def test_pruned_distances_equal_the_plain_pairwise():
    pairs, _ = _mixed_frames()
    for mask in (1.0, 3.0, 10.0):
        got = lane_distance_matrices([gl for gl, *_ in pairs], [pl for _, _, pl, _ in pairs], mask_threshold=mask)
        for (gl, _, pl, _), d in zip(pairs, got, strict=True):
            np.testing.assert_allclose(d, _plain_distance_matrix(gl, pl, mask), rtol=0, atol=1e-12)
            assert np.array_equal(d, lane_distance_matrix(gl, pl, mask_threshold=mask))  # batch = one frame


def test_bounding_box_pruning_keeps_pairs_just_below_the_mask():
    gt = straight(0, 20, 0.0)[None]  # through the ego: f = 1, Chamfer = the offset, the box gap = the offset
    assert lane_distance_matrix(gt, straight(0, 20, 3.0 - 1e-12)[None])[0, 0] == pytest.approx(3.0)
    assert lane_distance_matrix(gt, straight(0, 20, 3.0)[None])[0, 0] == 1024.0


@pytest.mark.parametrize("budget", [None, 40])
def test_batched_records_equal_frame_by_frame(monkeypatch, budget):
    import topogpt.metrics.functional.lane_distances as lane_distances

    if budget:  # many small batches
        monkeypatch.setattr(lane_distances, "PAIR_BUDGET", budget)
    pairs, confs = _mixed_frames()
    for conf in (None, confs):
        recs = lane_frame_records(*zip(*pairs, strict=True), conf)
        assert len(recs) == len(pairs)
        for i, ((gl, gt, pl, pt), rec) in enumerate(zip(pairs, recs, strict=True)):
            one = lane_frame_record(gl, gt, pl, pt, None if conf is None else conf[i])
            np.testing.assert_array_equal(rec.match, one.match)
            np.testing.assert_array_equal(rec.conf, one.conf)
            np.testing.assert_array_equal(rec.gt_topology, one.gt_topology)
            np.testing.assert_array_equal(rec.pred_topology, one.pred_topology)
            dist = _plain_distance_matrix(gl, pl)
            np.testing.assert_array_equal(rec.match, greedy_match(dist, one.conf, (1.0, 2.0, 3.0)))
        assert sum((r.match >= 0).sum() for r in recs) > 50  # the frames do match


def _sorted_vertex_ap(gt_rows, conf_rows):
    """The devkit's per-vertex AP by a stable sort of each row (reference for the sort-free code)."""
    gt, pred = gt_rows != 0, conf_rows > 0.5
    order = np.argsort(-conf_rows, axis=1, kind="stable")
    pred_s = np.take_along_axis(pred, order, axis=1)
    rel = np.take_along_axis(gt, order, axis=1) & pred_s
    precision = np.cumsum(rel, axis=1) / np.maximum(np.cumsum(pred_s, axis=1), 1)
    n_gt, n_pred = gt.sum(axis=1), pred.sum(axis=1)
    ap = (precision * rel).sum(axis=1) / np.maximum(n_gt, 1)
    return np.where((n_gt == 0) & (n_pred == 0), 1.0, np.where((n_gt == 0) | (n_pred == 0), 0.0, ap))


def test_vertex_ap_equals_the_sorted_ranking_bit_for_bit():
    rng = np.random.default_rng(4)
    for n in (1, 5, 9, 40):
        gt = (rng.random((300, n)) < 0.3).astype(float)
        levels = np.array([0.0, 0.3, 0.5, FILL_CONFIDENCE, 0.7, 1.0, np.nan])
        conf = np.where(rng.random((300, n)) < 0.5, levels[rng.integers(0, 7, (300, n))], rng.random((300, n)))
        np.testing.assert_array_equal(vertex_average_precision(gt, conf), _sorted_vertex_ap(gt, conf))


@pytest.mark.parametrize("budget", [None, 30])
def test_batched_topology_equals_frame_by_frame(monkeypatch, budget):
    import topogpt.metrics.functional.lane_level as lane_level

    if budget:  # one frame per batch
        monkeypatch.setattr(lane_level, "ENTRY_BUDGET", budget)
    pairs, confs = _mixed_frames()
    recs = lane_frame_records(*zip(*pairs, strict=True), confs)
    keeps = [r.conf >= 0.5 for r in recs]
    for ks in (None, keeps):
        batch = topology_vertex_aps_batch(recs, ks)
        for i, r in enumerate(recs):
            one = topology_vertex_aps(r, None if ks is None else ks[i])
            assert len(one) == 3 * 2 * r.num_gt
            np.testing.assert_array_equal(batch[i], one)
            gt = np.concatenate([r.gt_topology, r.gt_topology.T])
            ok = r.match >= 0 if ks is None else (r.match >= 0) & ks[i]
            for t in range(3):  # the filled matrix built plainly, then the sorted ranking
                c = (1.0 - r.gt_topology) * FILL_CONFIDENCE
                for p in np.flatnonzero(ok[t]):
                    for q in np.flatnonzero(ok[t]):
                        c[r.match[t, p], r.match[t, q]] = r.pred_topology[p, q]
                want = _sorted_vertex_ap(gt, np.concatenate([c, c.T]))
                np.testing.assert_array_equal(one[t * 2 * r.num_gt : (t + 1) * 2 * r.num_gt], want)
