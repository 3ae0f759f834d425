"""GEO / TOPO building blocks: CGNet's interpolated neighbour-list graph in decimetres
(`_InterpGraph`, `interpolate_graph`), candidate (pred, GT) node pairs within the match radius in
priority order (`_candidate_pairs`, from a uniform grid), the greedy one-to-one matcher
(`greedy_one_to_one`) and the greedy matching of every (pred sub-graph, GT sub-graph) couple
(`_subgraph_match`), both compiled (`graph_kernels`). The sub-graph propagation and
`geo_topo` itself live in the package `__init__`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from topogpt.metrics.functional.point_level.config import PointLevelConfig
from topogpt.metrics.functional.point_level.graph_kernels import greedy_match, subgraph_match_counts
from topogpt.metrics.functional.point_level.graphs import PointGraph, _first_occurrence
from topogpt.metrics.functional.point_level.grid_kernels import break_ties_by_index, close_pairs, interpolate_pairs


# -------------------------------------------------------------------------------- GEO / TOPO
@dataclass
class _InterpGraph:
    """CGNet's interpolated neighbour-list graph as arrays (decimetres)."""

    pos: np.ndarray  # (N, 2) float64 decimetres, insertion order
    indptr: np.ndarray  # (N + 1,) CSR of the neighbour lists, list order kept
    indices: np.ndarray  # (A,)
    steps: np.ndarray  # (A,) length of every neighbour step, decimetres


def _neighbour_pairs(graph: PointGraph, float32: bool = False) -> np.ndarray:
    """CGNet `nx_to_geo_topo_format` + the unordered dedupe of `interpolateGraph` as key pairs.

    Args:
        graph: the point graph.
        float32: form x * 10 in float32, as CGNet does on its float32 positions.

    Returns:
        (L, 4) int64 rows (x1, y1, x2, y2) of decimetre keys, in CGNet's iteration order.
    """
    if len(graph.edges) == 0:
        return np.zeros((0, 4), np.int64)
    if float32:
        keys = np.trunc(graph.nodes.astype(np.float32) * np.float32(10.0)).astype(np.int64)
    else:
        keys = np.trunc(graph.nodes * 10.0).astype(np.int64)  # int(x * 10), toward zero
    e = graph.edges[np.argsort(graph.edges[:, 0], kind="stable")]  # nx: grouped by source node
    pairs = np.concatenate([keys[e[:, 0]], keys[e[:, 1]]], axis=1)  # (E, 4)
    # dict keys k1 in first-appearance order, each key's neighbours in order, duplicates dropped
    src_key = pairs[:, :2]
    src_rank = _first_occurrence(src_key)[1]
    pairs = pairs[np.argsort(src_rank, kind="stable")]
    pairs = pairs[_first_occurrence(pairs)[0]]
    # each unordered pair once: drop (b, a) when (a, b) came earlier
    a, b = pairs[:, :2], pairs[:, 2:]
    swap = (a[:, 0] > b[:, 0]) | ((a[:, 0] == b[:, 0]) & (a[:, 1] > b[:, 1]))
    canon = np.where(swap[:, None], pairs[:, [2, 3, 0, 1]], pairs)
    return pairs[_first_occurrence(canon)[0]]


def interpolate_graph(graph: PointGraph, cfg: PointLevelConfig) -> _InterpGraph:
    """CGNet `interpolateGraph`: every edge cut into max(1, int(len / step)) pieces inside the window
    (compiled: `grid_kernels.interpolate_pairs`)."""
    step = cfg.interp_dist * 10.0
    wx = np.asarray(cfg.geo_window_x or cfg.bev.x_range, dtype=np.float64) * 10.0
    wy = np.asarray(cfg.geo_window_y or cfg.bev.y_range, dtype=np.float64) * 10.0
    pairs = _neighbour_pairs(graph, cfg.cgnet_graphs).astype(np.float64)
    empty = _InterpGraph(np.zeros((0, 2)), np.zeros(1, np.int64), np.zeros(0, np.int64), np.zeros(0))
    if len(pairs) == 0:
        return empty
    pos, indptr, indices, steps = interpolate_pairs(
        np.ascontiguousarray(pairs), step, float(wx[0]), float(wx[1]), float(wy[0]), float(wy[1]), cfg.directed
    )
    if len(pos) == 0:
        return empty
    return _InterpGraph(pos, indptr, indices, steps)


def rtree_order(pos: np.ndarray) -> np.ndarray:
    """Rank of every point in the order CGNet's `rtree` index returns it (`geotopo.topoMetric`).

    CGNet inserts box (x - 1, y - 1, x + 1, y + 1) of every GT node, one by one, into an
    `rtree.index.Index()` and lists each query's hits in the tree's traversal order, which is one
    fixed order of all entries (a query only prunes subtrees): ascending ids up to a leaf's
    capacity, shuffled by the node splits beyond. Ties of the squared distance at one predicted
    node are broken in this order, so it decides which of two equally near GT nodes is matched.
    Needs the `rtree` package (libspatialindex), as CGNet does.
    """
    try:
        import rtree
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError(
            "point-level metrics: the CGNet presets (cgnet_graphs) break distance ties in the order of "
            "CGNet's rtree index and need the 'rtree' package: pip install rtree"
        ) from e

    idx = rtree.index.Index()
    for i, (x, y) in enumerate(pos.tolist()):
        idx.insert(i, (x - 1, y - 1, x + 1, y + 1))
    rank = np.empty(len(pos), np.int64)
    if len(pos):
        lo, hi = pos.min(axis=0) - 2.0, pos.max(axis=0) + 2.0
        rank[np.array(list(idx.intersection((lo[0], lo[1], hi[0], hi[1]))), np.int64)] = np.arange(len(pos))
    return rank


def _candidate_pairs(
    pred_pos: np.ndarray, gt_pos: np.ndarray, radius: float, gt_rank: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(pred, gt) index pairs with squared distance < radius^2, sorted by (d^2, pred, gt).

    `gt_rank`: order GT nodes by this rank instead of their index (`rtree_order`). Compiled:
    `grid_kernels.close_pairs`.
    """
    if len(pred_pos) == 0 or len(gt_pos) == 0:
        z = np.zeros(0, np.int64)
        return z, z
    rank = np.arange(len(gt_pos), dtype=np.int64) if gt_rank is None else np.asarray(gt_rank, np.int64)
    pi, gi, r = close_pairs(
        np.ascontiguousarray(pred_pos, np.float64), np.ascontiguousarray(gt_pos, np.float64), radius, rank
    )
    # (d^2, pred, gt rank): the kernel lists (pred, gt rank); a quicksort made stable is 4x numpy's stable sort
    order = break_ties_by_index(r, np.argsort(r))
    return pi[order], gi[order]


def greedy_one_to_one(a: np.ndarray, b: np.ndarray, dense: bool = False) -> np.ndarray:
    """Sequential greedy matching of pairs given in priority order (compiled: `graph_kernels.greedy_match`).

    A pair is accepted iff neither of its nodes was taken by an earlier accepted pair.

    Args:
        a: (Q,) node ids on one side (any non-negative ints).
        b: (Q,) node ids on the other side.
        dense: the ids are already small (< a few times Q): skip renumbering them.

    Returns:
        (Q,) bool, accepted pairs.
    """
    if len(a) == 0:
        return np.zeros(0, bool)
    if not dense:
        _, a = np.unique(a, return_inverse=True)
        _, b = np.unique(b, return_inverse=True)
    a, b = np.asarray(a, np.int64).ravel(), np.asarray(b, np.int64).ravel()
    return greedy_match(a, b, int(a.max()) + 1, int(b.max()) + 1)


def _subgraph_match(
    sub_p: tuple[np.ndarray, np.ndarray],
    sub_g: tuple[np.ndarray, np.ndarray],
    pairs: tuple[np.ndarray, np.ndarray],
    n_pred: int,
    n_gt: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Greedy matching of every (pred sub-graph, GT sub-graph) couple; returns (p, r) per couple.

    Args:
        sub_p: (ptr (S + 1,), pred nodes) of the predicted sub-graphs (each set once).
        sub_g: (ptr (S + 1,), GT nodes) likewise.
        pairs: the frame's candidate (pred, GT) pairs in priority order.
        n_pred: predicted nodes in the frame.
        n_gt: GT nodes in the frame.
    """
    pp, gg = pairs
    (ptr_p, nodes_p), (ptr_g, nodes_g) = sub_p, sub_g
    size_p, size_g = np.diff(ptr_p), np.diff(ptr_g)
    pp, gg = np.asarray(pp, np.int64), np.asarray(gg, np.int64)
    matched = subgraph_match_counts(ptr_p, nodes_p, ptr_g, nodes_g, pp, gg, n_pred, n_gt)
    return matched / np.maximum(size_p, 1), matched / np.maximum(size_g, 1)
