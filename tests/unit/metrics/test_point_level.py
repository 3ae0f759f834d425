"""Hand-computed cases for the point-level metrics (docs/metrics.md, point level) and the class contract."""

from __future__ import annotations

import pickle

import cv2
import numpy as np
import pytest

from topogpt.data.scene.lane_graph import LaneGraph
from topogpt.metrics import PointLevelMetrics
from topogpt.metrics.functional import point_level_metrics
from topogpt.metrics.functional.point_level import (
    PRESETS,
    PointGraph,
    _InterpGraph,
    apls,
    geo_topo,
    graph_iou,
    greedy_one_to_one,
    gt_point_graph,
    interpolate_graph,
    pred_point_graph,
    propagate,
    propagate_all,
    render_graph,
    resolve_config,
    split_detection_accuracy,
)

CFG = PRESETS["openlanev2"]


def pg(nodes, edges):
    return PointGraph(np.asarray(nodes, dtype=np.float64), np.asarray(edges, dtype=np.int64).reshape(-1, 2))


def lane(x0, y0, x1, y1, k=11):
    t = np.linspace(0, 1, k)[:, None]
    return np.array([x0, y0]) * (1 - t) + np.array([x1, y1]) * t


def test_presets_and_overrides():
    ref = resolve_config("cgnet_reference", match_radius=1.0)
    assert ref.match_radius == 1.0 and ref.sequential_junctions and ref.iou_image == (30, 60)
    with pytest.raises(ValueError, match="unknown preset"):
        resolve_config("nope")
    with pytest.raises(ValueError, match="unknown parameter"):
        resolve_config("openlanev2", radius=3)
    with pytest.raises(ValueError, match="must be > 0"):
        resolve_config("openlanev2", interp_dist=0.0)
    assert PointLevelMetrics(match_radius=2.0).config.match_radius == 2.0


def test_graph_iou_by_pixels_and_cgnet_offset_bug():
    ref = PRESETS["cgnet_reference"]
    gt = pg([[0.5, 0.5], [3.5, 0.5]], [[0, 1]])  # pixels (0..3, 0): 4
    pred = pg([[0.5, 0.5], [1.5, 0.5]], [[0, 1]])  # pixels (0..1, 0): 2
    assert graph_iou(gt, pred, ref) == pytest.approx(2 / 4)
    # CGNet draws raw coordinates: a graph at negative x is invisible (0); the default shifts the box
    neg = pg([[-10.0, 5.0], [-3.0, 5.0]], [[0, 1]])
    assert render_graph(neg, ref).sum() == 0
    assert render_graph(neg, CFG).sum() > 0
    assert graph_iou(pg(np.zeros((0, 2)), []), pg(np.zeros((0, 2)), []), CFG) == 0.0  # both empty


def test_polylines_draw_as_cv2_line():
    rng = np.random.default_rng(0)
    segs = rng.integers(-5, 70, size=(200, 2, 2)).astype(np.int32)
    a = np.zeros((64, 104), np.uint8)
    for s in segs:
        cv2.line(a, tuple(map(int, s[0])), tuple(map(int, s[1])), 255, 1, cv2.LINE_8)
    b = np.zeros_like(a)
    cv2.polylines(b, list(segs), False, 255, 1, cv2.LINE_8)
    np.testing.assert_array_equal(a, b)


def test_sda_rules():
    fork = pg([[0, 0], [10, 0], [20, 0], [20, 5]], [[0, 1], [1, 2], [1, 3]])  # split at (10, 0)
    near = pg([[0, 0], [10.6, 0], [20, 0], [20, 5]], [[0, 1], [1, 2], [1, 3]])
    far = pg([[0, 0], [11.2, 0], [20, 0], [20, 5]], [[0, 1], [1, 2], [1, 3]])
    chain = pg([[0, 0], [10, 0], [20, 0]], [[0, 1], [1, 2]])
    assert split_detection_accuracy(fork, near, CFG) == 1.0  # 0.6 m < 1 m
    assert split_detection_accuracy(fork, far, CFG) == 0.0  # 1.2 m: P = R = 0
    assert np.isnan(split_detection_accuracy(chain, fork, CFG))  # no GT split: NaN, frame skipped
    assert split_detection_accuracy(fork, chain, CFG) == 0.0  # none predicted
    merge = pg([[0, 0], [0, 5], [10, 0], [20, 0]], [[0, 2], [1, 2], [2, 3]])  # in-degree 2 counts too
    assert split_detection_accuracy(merge, merge, CFG) == 1.0


def test_geo_by_hand():
    # GT 1 m: keys (0,0)-(10,0) dm, step 2.5 dm -> 5 nodes; pred 0.5 m -> 3 nodes, all on GT nodes
    gt, pred = pg([[0, 0], [1, 0]], [[0, 1]]), pg([[0, 0], [0.5, 0]], [[0, 1]])
    assert len(interpolate_graph(gt, CFG).pos) == 5 and len(interpolate_graph(pred, CFG).pos) == 3
    g_f1, t_f1, jt_f1 = geo_topo(gt, pred, CFG)
    assert g_f1 == pytest.approx(2 * 1 * 0.6 / 1.6)  # P 3/3, R 3/5
    assert np.isnan(jt_f1)  # no GT split point
    # TOPO from pair 0 only (< 10 accepted): pred sub {0, 2.5, 5} (3), GT sub: 5 nodes within 8 m -> p 1, r 3/5
    assert t_f1 == pytest.approx(2 * (1 * 1) * (0.6 * 0.6) / (1 + 0.36))
    # shifted 0.6 m: nothing within 0.5 m
    off = pg([[0, 0.6], [1, 0.6]], [[0, 1]])
    assert geo_topo(gt, off, CFG)[:2] == (0.0, 0.0)
    assert np.isnan(geo_topo(gt, off, PRESETS["cgnet_reference"])[1])  # CGNet's NaN TOPO without a match
    assert geo_topo(gt, pg(np.zeros((0, 2)), []), CFG) == (0.0, 0.0, 0.0)  # no predicted node


def test_decimetre_keys_truncate_toward_zero():
    g = interpolate_graph(pg([[-0.19, 0.0], [0.19, 0.0]], [[0, 1]]), CFG)  # keys (-1, 0), (1, 0)
    np.testing.assert_array_equal(np.sort(g.pos[:, 0]), [-1.0, 1.0])


def _csr(adj, steps):
    indptr, indices, lengths = [0], [], []
    for node in range(len(adj)):
        indices += adj[node]
        lengths += [steps[node, n] for n in adj[node]]
        indptr.append(len(indices))
    return indptr, indices, lengths


def test_topo_dfs_order_matters():
    # s=0 -> a=1 (7), s -> b=2 (1), b -> a (1), a -> c=3 (2), c -> d=4 (5); depth limit 8
    steps = {(0, 1): 7.0, (0, 2): 1.0, (2, 1): 1.0, (1, 3): 2.0, (3, 4): 5.0}
    st = np.zeros((5, 5))
    for (u, v), w in steps.items():
        st[u, v] = w
    a_first = _csr([[1, 2], [3], [1], [4], []], st)
    b_first = _csr([[2, 1], [3], [1], [4], []], st)
    # LIFO: with [a, b] pushed, b pops first and reaches a at depth 2 -> c (4) -> d (9, kept, not expanded)
    assert sorted(propagate(a_first, 0, 8.0)) == [0, 1, 2, 3, 4]
    # with [b, a], a pops first at depth 7 -> c at 9 is not expanded; a is visited, so b cannot reopen it
    assert sorted(propagate(b_first, 0, 8.0)) == [0, 1, 2, 3]
    # the compiled DFS, from every start at once, visits the same sets
    for lists in (a_first, b_first):
        graph = _InterpGraph(np.zeros((5, 2)), *(np.asarray(x) for x in lists))
        ptr, nodes = propagate_all(graph, np.arange(5), 8.0)
        for s in range(5):
            assert sorted(nodes[ptr[s] : ptr[s + 1]].tolist()) == sorted(propagate(lists, s, 8.0))


def test_greedy_one_to_one_equals_sequential_greedy():
    rng = np.random.default_rng(1)
    for scale in (1, 10**9):  # small ids, and ids far apart (renumbered)
        for _ in range(50):
            q = int(rng.integers(0, 60))
            a, b = rng.integers(0, 8, q) * scale, rng.integers(0, 8, q) * scale
            used_a, used_b, want = set(), set(), np.zeros(q, bool)
            for k in range(q):
                if a[k] not in used_a and b[k] not in used_b:
                    want[k] = True
                    used_a.add(a[k])
                    used_b.add(b[k])
            np.testing.assert_array_equal(greedy_one_to_one(a, b), want)


def test_apls_known_path_lengths():
    gt = pg([[0, 0], [10, 0], [20, 0]], [[0, 1], [1, 2]])
    pred = pg([[0, 0], [10, 0], [26, 0]], [[0, 1], [1, 2]])
    # C1: GT C=(20,0) snaps onto pred edge (10,0)-(26,0): all 6 GT paths exact -> 1
    # C2: pred (26,0) is 6 m from GT: 4 of 6 pred paths touch it -> cost 1 each -> 1/3
    assert apls(gt, pred, CFG) == pytest.approx(2 * 1 * (1 / 3) / (1 + 1 / 3))
    assert apls(gt, gt, CFG) == pytest.approx(1.0)
    # a detour: GT straight 20 m, pred goes via (10, 0.4) -> path 20.016 m: cost |dL| / L
    det = pg([[0, 0], [10, 0.4], [20, 0]], [[0, 1], [1, 2]])
    l_pred = 2 * np.hypot(10, 0.4)
    val = apls(pg([[0, 0], [20, 0]], [[0, 1]]), det, CFG)
    c1 = 1 - min(1, abs(20 - l_pred) / 20)  # GT nodes are pred endpoints
    # C2: pred (10, 0.4) snaps 0.4 m onto GT; pred paths: ends 20 m apart, (0,0)-(10,.4) 10.008 vs 10
    l_half = np.hypot(10, 0.4)
    costs = [abs(l_pred - 20) / l_pred] * 2 + [abs(l_half - 10) / l_half] * 4
    c2 = 1 - np.mean(costs)
    assert val == pytest.approx(2 * c1 * c2 / (c1 + c2))
    assert apls(pg(np.zeros((0, 2)), []), pred, CFG) == 0.0


def test_gt_repair_and_pred_junctions():
    a, b = lane(0, 0, 10, 0), lane(10, 0, 20, 0)
    # GT edge 0 -> 1 with lane 1 stored backwards: end(0) == end(1) -> lane 1 reversed, chain continuous
    g = gt_point_graph(LaneGraph(np.stack([a, b[::-1]]), [(0, 1)]), CFG)
    assert g.num_nodes == 21 and len(g.edges) == 20
    out_deg = np.bincount(g.edges[:, 0], minlength=g.num_nodes)
    assert (out_deg <= 1).all()
    # prediction: end(0) (10, 0) and start(1) (10, 1) meet at their mean (10, 0.5)
    p = pred_point_graph(LaneGraph(np.stack([a, lane(10, 1, 20, 1)]), [(0, 1)]), CFG)
    assert p.num_nodes == 21 and any(np.allclose(n, [10, 0.5]) for n in p.nodes)
    # two predecessors into one lane: the default keeps both edges, CGNet's sequential update loses one
    lanes = np.stack([lane(0, 0, 10, 0), lane(0, 2, 10, 1), lane(10, 0.5, 20, 0.5)])
    fixed = pred_point_graph(LaneGraph(lanes, [(0, 2), (1, 2)]), CFG)
    quirk = pred_point_graph(LaneGraph(lanes, [(0, 2), (1, 2)]), PRESETS["cgnet_reference"])
    in_deg = np.bincount(fixed.edges[:, 1], minlength=fixed.num_nodes)
    assert in_deg.max() == 2  # a merge node
    assert np.bincount(quirk.edges[:, 1], minlength=quirk.num_nodes).max() == 1  # connection lost


def test_identity_scores_one():
    import metric_frames

    pairs = metric_frames.make_pairs(seed=2, n=4)
    g = [metric_frames.to_graph(gl, gt) for gl, gt, _, _ in pairs]
    out = point_level_metrics(g, g)
    for k in ("SDA", "G-F1", "T-F1", "JT-F1", "APLS"):
        assert out[k] == pytest.approx(1.0), k
    assert out["G-IoU"] == pytest.approx(1.0, abs=1e-6)


def test_class_matches_functional_and_pickles():
    import metric_frames

    pairs = metric_frames.make_pairs(seed=4, n=5, strength=0.5)
    preds = [metric_frames.to_graph(pl, pt) for _, _, pl, pt in pairs]
    targets = [metric_frames.to_graph(gl, gt) for gl, gt, _, _ in pairs]
    ref = point_level_metrics(preds, targets)
    m = PointLevelMetrics()
    batch = m(preds[:2], targets[:2])
    assert float(batch["G-F1"]) == pytest.approx(point_level_metrics(preds[:2], targets[:2])["G-F1"], abs=1e-12)
    m.update(preds[2:], targets[2:])
    out = m.compute()
    for k, v in ref.items():
        np.testing.assert_allclose(float(out[k]), v, atol=1e-12, equal_nan=True)
    assert float(pickle.loads(pickle.dumps(m)).compute()["APLS"]) == pytest.approx(ref["APLS"], abs=1e-12)
    m.reset()
    with pytest.warns(UserWarning, match="before the ``update``"):
        assert np.isnan(float(m.compute()["G-IoU"]))


def test_cgnet_presets_clamp_only_with_the_nuscenes_crop():
    far = LaneGraph(np.stack([lane(10, 0, 40, 0)]))  # reaches past the 15 m patch edge
    assert pred_point_graph(far, PRESETS["cgnet_reference"]).nodes[:, 0].max() == 40.0  # CGNet clamps nothing
    assert pred_point_graph(far, PRESETS["cgnet_nuscenes"]).nodes[:, 0].max() == 15.0  # its pipeline's crop
    assert pred_point_graph(far, CFG).nodes[:, 0].max() == 40.0  # inside the OpenLane-V2 box: untouched


def test_cgnet_gt_repair_rule():
    a = lane(0, 0, 10, 0)
    # end(0) and start(1) differ in y only: CGNet repairs nothing and adds no edge, the default adds end -> start
    c = lane(10, 3, 20, 0)  # starts at (10, 3): x equal, y differs
    g_cg = gt_point_graph(LaneGraph(np.stack([a, c]), [(0, 1)]), PRESETS["cgnet_reference"])
    g_def = gt_point_graph(LaneGraph(np.stack([a, c]), [(0, 1)]), CFG)
    assert len(g_cg.edges) == 20 and len(g_def.edges) == 21
    # both coordinates differ and the starts differ: CGNet reverses lane j whatever its end
    d = lane(20, 5, 11, 1)  # reversed lane, its end not at (10, 0) either
    g = gt_point_graph(LaneGraph(np.stack([a, d]), [(0, 1)]), PRESETS["cgnet_reference"])
    assert np.allclose(g.nodes[11], [11, 1])  # lane 1 now runs (11, 1) -> (20, 5)
    # a reversed successor (both coordinates differ at the joint) is flipped and the junction merges
    e = lane(10, 0, 20, 5)[::-1]
    g = gt_point_graph(LaneGraph(np.stack([a, e]), [(0, 1)]), PRESETS["cgnet_reference"])
    assert g.num_nodes == 21 and len(g.edges) == 20 and [10, 11] in g.edges.tolist()


def test_cgnet_graphs_keep_self_loops_and_order_edges():
    # clamped into the patch, the last points of a lane coincide: CGNet keeps the self-loop it leaves
    g = gt_point_graph(LaneGraph(np.stack([lane(5, 0, 25, 0)])), PRESETS["cgnet_nuscenes"])
    loops = g.edges[g.edges[:, 0] == g.edges[:, 1]]
    assert len(loops) == 1 and np.allclose(g.nodes[loops[0, 0]], [15, 0])
    assert (np.diff(g.edges[:, 0] * g.num_nodes + g.edges[:, 1]) > 0).all()  # (source, target) order
    assert split_detection_accuracy(g, g, PRESETS["cgnet_nuscenes"]) == 1.0  # the loop makes a "split"
    g = gt_point_graph(LaneGraph(np.stack([lane(5, 0, 25, 0)])), resolve_config("cgnet_nuscenes", cgnet_graphs=False))
    assert (g.edges[:, 0] != g.edges[:, 1]).all()


def test_cgnet_decimetre_keys_in_float32():
    # 0.7 in float32 is 0.699999988; times 10 rounds to 7.0 in float32, 6.99999988 in float64
    g = pg(np.array([[0.7, 0.0], [2.0, 0.0]], np.float32).astype(np.float64), [[0, 1]])
    assert interpolate_graph(g, PRESETS["cgnet_reference"]).pos[0, 0] == 7.0
    assert interpolate_graph(g, CFG).pos[0, 0] == 6.0


def test_cgnet_geo_without_predicted_nodes_is_zero():
    empty = pg(np.zeros((0, 2)), [])
    outside = pg([[20, 0], [25, 0]], [[0, 1]])  # outside CGNet's GEO window: no GT node either
    assert np.isnan(geo_topo(outside, empty, resolve_config("cgnet_reference", geo_zero_without_pred=False))).all()
    assert geo_topo(outside, empty, PRESETS["cgnet_reference"]) == (0.0, 0.0, 0.0)


def test_cgnet_apls_charges_unsnapped_nodes_for_short_paths():
    gt = pg([[0, 0], [3, 0], [6, 0], [9, 0]], [[0, 1], [1, 2], [2, 3]])
    pred = pg([[0, 0], [6.0, 0]], [[0, 1]])  # GT node (9, 0) snaps nowhere
    cfg = resolve_config("openlanev2", apls_unsnapped_all_pairs=True)
    # GT pairs >= 5 m: (0,6), (0,9), (3,9) and reverses; (9, 0) and (9, 3) unsnapped: cost 1 each way;
    # CGNet also charges the unsnapped start (9, 0) for its 3 m path to (6, 0)
    from topogpt.metrics.functional.point_level import _path_score

    c_default, c_cgnet = _path_score(gt, pred, CFG), _path_score(gt, pred, cfg)
    assert c_default == pytest.approx(1 - 4 / 6)  # 6 pairs, 4 touching (9, 0) cost 1
    assert c_cgnet == pytest.approx(1 - 5 / 7)  # plus (9,0) -> (6,0), 3 m, cost 1


def test_cgnet_apls_renames_a_node_after_the_last_point_landing_on_it():
    from topogpt.metrics.functional.point_level import _snap

    # a GT lane running 0.4 m past the end of the predicted one: its last three points all project
    # onto the predicted end (10, 0), which CGNet renames after each in turn; only (10.4, 0) keeps it
    points = np.array([[0, 0], [5, 0.1], [10, 0], [10.2, 0], [10.4, 0]], np.float64)
    nodes, edges = np.array([[0, 0], [10, 0]], np.float64), np.array([[0, 1]])
    where_default = _snap(points, nodes, edges, CFG)[3]
    nodes2, edges2, _, where = _snap(points, nodes, edges, resolve_config("openlanev2", apls_renaming=True))
    assert where_default.tolist() == [0, 2, 1, 1, 1]
    assert where.tolist() == [0, 2, -1, -1, 1]
    np.testing.assert_array_equal(nodes2[2], [5, 0])  # the inside point splits the edge
    assert sorted(map(tuple, np.sort(edges2, axis=1).tolist())) == [(0, 2), (1, 2)]


def test_cgnet_apls_short_edge_renames_its_first_node():
    from topogpt.metrics.functional.point_level import _snap

    # a dead-end edge 0.045 m long in x and in y: a point beyond its far end lands on the far end (1),
    # but CGNet's coincidence test (0.05 m in x and in y) checks the edge's first node first and
    # renames that one (0); by default, the far end is the only node within 0.05 m of the projection
    nodes = np.array([[0, 0], [0.045, 0.045], [-10, 0]], np.float64)
    edges = np.array([[0, 1], [0, 2]])
    beyond = np.array([[0.245, 0.245]])
    assert _snap(beyond, nodes, edges, resolve_config("openlanev2", apls_renaming=True))[3].tolist() == [0]
    assert _snap(beyond, nodes, edges, CFG)[3].tolist() == [1]
