"""The vectorised point-level path equals the previous exact implementation, bit for bit.

`reference_point_level.py` is a frozen copy of the implementation before the speed work (Python
DFS per start, list-based sub-graph matching, np.unique(axis=0) de-duplication, ball-query
snapping). Frames: the built-in example scenes (intersections with many merges and forks) and
random multi-road frames, perturbed (lanes dropped, jittered, split, reversed, added; edges flipped).
"""

from __future__ import annotations

import numpy as np
import pytest
import reference_point_level as ref
from metric_frames import make_pairs, perturb, to_graph

from topogpt.data.scene.examples import example_graphs
from topogpt.metrics.functional import point_level as fast


def _frames():
    rng = np.random.default_rng(7)
    out = []
    for g in example_graphs():
        lanes = np.concatenate([g.lanes, np.zeros((*g.lanes.shape[:2], 1), np.float32)], axis=-1).astype(np.float64)
        topo = g.adjacency().astype(np.float64)
        pl, pt = perturb(rng, lanes, topo, k=g.num_points, strength=float(rng.choice([0.5, 1.0])))
        out.append((to_graph(pl, pt), to_graph(lanes, topo)))
    for gl, gt, pl, pt in make_pairs(3, 16, strength=0.7):
        out.append((to_graph(pl, pt), to_graph(gl, gt)))
    return out


FRAMES = _frames()

#: The frozen reference's parameter sets in today's fields: its "cgnet_reference" clamped every point
#: into the patch and built the graphs our way (the CGNet presets now follow CGNet's code:
#: test_point_level_cgnet.py).
OLD_CGNET = {
    "clamp": True,
    "cgnet_graphs": False,
    "geo_zero_without_pred": False,
    "apls_unsnapped_all_pairs": False,
    "apls_renaming": False,
}


def _configs(preset):
    extra = OLD_CGNET if preset == "cgnet_reference" else {}
    return fast.resolve_config(preset, **extra), ref.resolve_config(preset)


CHUNK = 4


@pytest.mark.parametrize("lo", range(0, len(FRAMES), CHUNK))
@pytest.mark.parametrize("preset", ["openlanev2", "cgnet_reference"])
def test_fast_point_level_equals_reference_on_random_frames(preset, lo):
    assert len(FRAMES) == 32
    frames = FRAMES[lo : lo + CHUNK]
    cfg, cfg_ref = _configs(preset)
    got = np.array([fast.point_level_frame(p, t, cfg) for p, t in frames])
    want = np.array([ref.point_level_frame(p, t, cfg_ref) for p, t in frames])
    assert np.isfinite(want[:, 2]).sum() >= CHUNK // 2  # frames with real GEO / TOPO values
    np.testing.assert_array_equal(got, want)  # NaN where NaN, equal bits elsewhere


def test_fast_undirected_mode_equals_reference():
    # undirected neighbour lists: every walk meets cycles and two-way steps (the DFS fallback)
    cfg, cfg_ref = fast.resolve_config(directed=False), ref.resolve_config(directed=False)
    for p, t in FRAMES[:32:8]:
        got = fast.geo_topo(fast.gt_point_graph(t, cfg), fast.pred_point_graph(p, cfg), cfg)
        want = ref.geo_topo(ref.gt_point_graph(t, cfg_ref), ref.pred_point_graph(p, cfg_ref), cfg_ref)
        np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("directed", [True, False])
def test_compiled_dfs_equals_sequential_dfs(directed):
    cfg = fast.resolve_config(directed=directed)
    revisits = 0
    for p, t in FRAMES[:32:4]:
        for g in (fast.pred_point_graph(p, cfg), fast.gt_point_graph(t, cfg)):
            ig = fast.interpolate_graph(g, cfg)
            starts = np.arange(1, len(ig.pos), 7)
            ptr, node = fast.propagate_all(ig, starts, 80.0)
            lists = (ig.indptr.tolist(), ig.indices.tolist(), ig.steps.tolist())
            for i, s in enumerate(starts.tolist()):
                want = ref.propagate(lists, s, 80.0)
                assert sorted(node[ptr[i] : ptr[i + 1]].tolist()) == sorted(want), (i, s)
            revisits += int((np.bincount(ig.indices, minlength=len(ig.pos)) > 1).sum())
    assert revisits > 0  # merges: nodes reached from two sides, where the DFS order decides


def test_compiled_searches_equal_scipy_dijkstra():
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    rng = np.random.default_rng(3)
    for p, t in FRAMES[:32:5]:
        for g in (
            fast.pred_point_graph(p, fast.PRESETS["openlanev2"]),
            fast.gt_point_graph(t, fast.PRESETS["openlanev2"]),
        ):
            e, length = fast._undirected(g)
            length = np.where(rng.random(len(length)) < 0.05, 0.0, length)  # zero-length edges too
            n = g.num_nodes
            w = np.maximum(length, np.finfo(np.float64).tiny)
            m = coo_matrix((w, (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
            src = rng.choice(n, size=min(n, 40), replace=False)
            for limit in (np.inf, 12.5):
                want = dijkstra(m, directed=False, indices=src, limit=limit)
                np.testing.assert_array_equal(_searches(n, e, length, src, limit), want)


def _searches(n, edges, length, sources, limit):
    """(S, n) distances from APLS's compiled single-source search (`graph_kernels._sssp`), one source at a time."""
    from topogpt.metrics.functional.point_level.apls_metric import _csr
    from topogpt.metrics.functional.point_level.graph_kernels import _sssp

    graph = _csr(n, edges, length)
    out = np.full((len(sources), n), np.inf)
    queue, queued, touched = np.empty(n, np.int64), np.zeros(n, bool), np.empty(n, np.int64)
    for row, s in enumerate(sources):
        _sssp(*graph, int(s), float(limit), out[row], queue, queued, touched)
    return out


def test_first_occurrence_equals_np_unique():
    rng = np.random.default_rng(0)
    for rows in (
        rng.integers(-3, 3, size=(200, 2)),
        rng.integers(-5, 5, size=(300, 4)),
        np.round(rng.normal(size=(200, 2)), 1) * np.where(rng.random((200, 1)) < 0.2, -0.0, 1.0),
    ):
        _, first, inv = np.unique(rows + 0, axis=0, return_index=True, return_inverse=True)
        rank = np.empty(len(first), np.int64)
        rank[np.argsort(first, kind="stable")] = np.arange(len(first))
        got_first, got_group = fast._first_occurrence(rows)
        np.testing.assert_array_equal(got_first, np.sort(first))
        np.testing.assert_array_equal(got_group, rank[inv.ravel()])
    f, g = fast._first_occurrence(np.array([[0.0, 1.0], [-0.0, 1.0]]))  # -0.0 == 0.0, as np.unique
    assert f.tolist() == [0] and g.tolist() == [0, 0]


@pytest.mark.parametrize("radius", [5.0, 0.05])  # the cell grid, and KD-trees for a tiny radius
def test_candidate_pairs_equal_reference(radius):
    rng = np.random.default_rng(1)
    a = np.round(rng.uniform(-520, 520, (3000, 2)), 1)
    b = np.concatenate([a[:1500] + rng.normal(0, 0.3 * radius, (1500, 2)), a[1500:1700]])  # incl. exact copies
    got, want = fast._candidate_pairs(a, b, radius), ref._candidate_pairs(a, b, radius)
    assert len(want[0]) > 200
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(got[1], want[1])


def _dfs_first_visits(indptr, indices, steps, start, max_depth):
    """`propagate` listing the nodes in the order they are first popped (the compiled DFS's order)."""
    seen, order, stack = set(), [], [(start, 0.0)]
    while stack:
        cur, depth = stack.pop()
        if cur not in seen:
            seen.add(cur)
            order.append(cur)
        if depth >= max_depth:
            continue
        stack.extend(
            (indices[k], depth + steps[k]) for k in range(indptr[cur], indptr[cur + 1]) if indices[k] not in seen
        )
    return order


def test_compiled_dfs_with_a_full_stack_equals_sequential_dfs():
    """Hubs of 300 neighbours fill the compiled DFS's first stack (64): the searches redone with a larger
    one give the same nodes in the same order, and more nodes than 4 per start (the first buffer)."""
    from topogpt.metrics.functional.point_level.matching import _InterpGraph

    rng = np.random.default_rng(5)
    n = 900
    src = np.concatenate([np.zeros(300, np.int64), np.arange(1, 300), rng.integers(0, n, 2000)])
    dst = np.concatenate([np.arange(1, 301), np.arange(2, 301), rng.integers(0, n, 2000)])
    order = np.argsort(src, kind="stable")
    indptr = np.searchsorted(src[order], np.arange(n + 1)).astype(np.int64)
    indices, steps = dst[order].astype(np.int64), rng.uniform(0.1, 3.0, len(order))
    graph = _InterpGraph(np.zeros((n, 2)), indptr, indices, steps)
    starts = np.array([0, 5, 0, 17, 299, 0], np.int64)
    for depth in (2.0, 80.0):
        ptr, nodes = fast.propagate_all(graph, starts, depth)
        lists = (indptr.tolist(), indices.tolist(), steps.tolist())
        for i, s in enumerate(starts.tolist()):
            assert nodes[ptr[i] : ptr[i + 1]].tolist() == _dfs_first_visits(*lists, s, depth), (depth, i)
            assert sorted(nodes[ptr[i] : ptr[i + 1]].tolist()) == sorted(ref.propagate(lists, s, depth))
    assert ptr[1] > 64


def test_break_ties_by_index_equals_a_stable_sort():
    """Runs of equal keys of every length (short ones by insertion, long ones sorted) come out by index."""
    from topogpt.metrics.functional.point_level.grid_kernels import break_ties_by_index

    rng = np.random.default_rng(2)
    keys = np.concatenate([np.full(100, 3.0), rng.integers(0, 40, 500).astype(np.float64), np.full(33, 1.5)])
    keys = keys[rng.permutation(len(keys))]
    got = break_ties_by_index(keys, np.argsort(keys))  # quicksort: runs in any order
    np.testing.assert_array_equal(got, np.argsort(keys, kind="stable"))


def test_nearest_nodes_equal_brute_force():
    """The grid's cells (grown to about 4 nodes each) find the nearest node within the radius, the lowest
    index on ties, as a scan over all nodes."""
    from topogpt.metrics.functional.point_level.grid_kernels import nearest_nodes

    rng = np.random.default_rng(4)
    nodes = np.round(rng.uniform(-50, 50, (400, 2)), 1)
    nodes = np.concatenate([nodes, nodes[:50]])  # exact copies: ties
    points = np.concatenate([nodes[::3] + rng.normal(0, 0.03, (150, 2)), nodes[:40], rng.uniform(-50, 50, (100, 2))])
    for radius in (0.05, 0.5, 3.0):
        best, dist = nearest_nodes(points, nodes, radius)
        d = np.sqrt(((points[:, None, :] - nodes[None, :, :]) ** 2).sum(-1))
        d = np.where(d <= radius, d, np.inf)
        want = np.where(np.isfinite(d.min(1)), d.argmin(1), -1)
        np.testing.assert_array_equal(best, want)
        np.testing.assert_array_equal(dist, d.min(1))
