"""APLS (average path length similarity): unique undirected edges with lengths (`_undirected`),
snapping one graph's nodes into the other (`_snap`: reuse a nearby node, else split the nearest edge
within `apls_snap`), the one-way path score C = 1 - mean |L - L'| / L (`_path_score`, its searches and
costs compiled: `graph_kernels.path_costs`) and `apls`, the harmonic mean of both directions.
"""

from __future__ import annotations

import numpy as np

from topogpt.metrics.functional.point_level.config import PointLevelConfig
from topogpt.metrics.functional.point_level.graph_kernels import csr_by_source, path_costs
from topogpt.metrics.functional.point_level.graphs import PointGraph
from topogpt.metrics.functional.point_level.grid_kernels import nearest_edges, nearest_nodes


def _undirected(graph: PointGraph) -> tuple[np.ndarray, np.ndarray]:
    """Unique undirected edges (E', 2) with u < v and their lengths."""
    if len(graph.edges) == 0:
        return np.zeros((0, 2), np.int64), np.zeros(0)
    e = np.sort(graph.edges, axis=1)
    n = max(graph.num_nodes, 1)
    key = np.unique(e[:, 0] * n + e[:, 1])  # lexicographic (u, v) order
    e = np.stack([key // n, key % n], axis=1)
    return e, np.linalg.norm(graph.nodes[e[:, 0]] - graph.nodes[e[:, 1]], axis=1)


def _snap(points: np.ndarray, nodes: np.ndarray, edges: np.ndarray, cfg: PointLevelConfig):
    """Insert `points` into a graph (nodes, undirected edges): nearest edge within `apls_snap`.

    A point within `apls_reuse` of a node (first: any node; else an endpoint of its nearest edge)
    becomes that node; otherwise its nearest edge is split at the projection.

    Returns:
        (nodes', edges', lengths', node id of every point or -1).
    """
    n = len(nodes)
    where = np.full(len(points), -1, np.int64)
    if len(edges) == 0 or len(points) == 0:
        e, length = (
            edges,
            np.linalg.norm(nodes[edges[:, 0]] - nodes[edges[:, 1]], axis=1) if len(edges) else np.zeros(0),
        )
        return nodes, e, length, where
    best, t_b, proj_b, d_b = nearest_edges(points, nodes, edges, cfg.apls_snap)
    ok = d_b <= cfg.apls_snap
    ea, eb = edges[best, 0], edges[best, 1]
    if cfg.apls_renaming:
        split, split_node = _renaming_snap(where, ok, t_b, best, nodes, ea, eb)
    else:
        near_a = np.linalg.norm(proj_b - nodes[ea], axis=1) <= cfg.apls_reuse
        near_b = np.linalg.norm(proj_b - nodes[eb], axis=1) <= cfg.apls_reuse
        where[ok & near_a] = ea[ok & near_a]
        where[ok & ~near_a & near_b] = eb[ok & ~near_a & near_b]
        # A node of the graph within `apls_reuse` wins over any edge: with clipped lanes, border
        # segments overlap, and splitting another lane's edge under an existing node would cut paths.
        nearest, d_node = nearest_nodes(points, nodes, cfg.apls_reuse)  # lowest node index on ties
        on_node = ok & (d_node <= cfg.apls_reuse)
        where[on_node] = nearest[on_node]
        split = np.flatnonzero(ok & ~near_a & ~near_b & ~on_node)
        split_node = n + np.arange(len(split))
        where[split] = split_node
    new_nodes = proj_b[split]
    nodes2 = np.concatenate([nodes, new_nodes])
    keep_edge = np.ones(len(edges), bool)
    keep_edge[best[split]] = False
    # each split edge becomes a chain a - new points (sorted by t) - b
    order = np.lexsort((t_b[split], best[split]))
    s_edge, s_node = best[split][order], split_node[order]
    first = np.ones(len(order), bool)
    first[1:] = s_edge[1:] != s_edge[:-1]
    last = np.ones(len(order), bool)
    last[:-1] = s_edge[1:] != s_edge[:-1]
    prev = np.where(first, edges[s_edge, 0], np.roll(s_node, 1))
    chain = [np.stack([prev, s_node], axis=1), np.stack([s_node[last], edges[s_edge[last], 1]], axis=1)]
    edges2 = np.concatenate([edges[keep_edge], *chain])
    length2 = np.linalg.norm(nodes2[edges2[:, 0]] - nodes2[edges2[:, 1]], axis=1)
    return nodes2, edges2, length2, where


def _renaming_snap(
    where: np.ndarray,
    ok: np.ndarray,
    t: np.ndarray,
    best: np.ndarray,
    nodes: np.ndarray,
    ea: np.ndarray,
    eb: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """CGNet's point-by-point insertion with renaming, on the nearest edges found (`where` filled in).

    A projection clipped to an edge's end (t = 0 or 1) lands on that node; points projecting onto
    the same place inside an edge share one new node. Every node a point lands on is renamed after
    it, so only the last of them (in point order) keeps it; the others stay -1 (unsnapped).

    Returns:
        (one point of each new node (P,), the new nodes' ids n, n + 1, ...).
    """
    at_a = ok & (t <= 0.0)
    at_b = ok & (t >= 1.0) & ~at_a
    inside = np.flatnonzero(ok & ~at_a & ~at_b)
    # A point at an edge's end renames the edge's first node (networkx's u: the lower id) whenever
    # the point lies within 0.05 m of it in x and y: on an edge that short and not yet split by an
    # earlier point, landing at its far end renames its near end.
    first_split = np.full(int(best.max(initial=0)) + 1, len(where))
    np.minimum.at(first_split, best[inside], inside)
    short = np.all(np.abs(nodes[eb] - nodes[ea]) <= 0.05, axis=1) & (first_split[best] > np.arange(len(where)))
    where[at_a], where[at_b] = ea[at_a], np.where(short, ea, eb)[at_b]
    order = inside[np.lexsort((t[inside], best[inside]))]
    new = np.ones(len(order), bool)
    new[1:] = (best[order][1:] != best[order][:-1]) | (t[order][1:] != t[order][:-1])
    n = len(nodes)
    where[order] = n + np.cumsum(new) - 1
    split = order[new]
    landed = np.flatnonzero(where >= 0)
    by_node = landed[np.lexsort((landed, where[landed]))]  # per node: points in order, the last keeps it
    renamed = np.zeros(len(by_node), bool)
    renamed[:-1] = where[by_node][1:] == where[by_node][:-1]
    where[by_node[renamed]] = -1
    return split, n + np.arange(len(split))


def _csr(n: int, edges: np.ndarray, length: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The undirected graph as CSR (indptr, neighbours, lengths): both directions of every edge."""
    # zero-length edges count as the smallest positive length (as when they lived in a sparse matrix)
    w = np.maximum(length, np.finfo(np.float64).tiny)
    src = np.concatenate([edges[:, 0], edges[:, 1]]).astype(np.int64)
    dst = np.concatenate([edges[:, 1], edges[:, 0]]).astype(np.int64)
    return csr_by_source(n, src, dst, np.concatenate([w, w]))


def _path_score(
    src: PointGraph,
    dst: PointGraph,
    cfg: PointLevelConfig,
    src_und: tuple[np.ndarray, np.ndarray] | None = None,
    dst_und: tuple[np.ndarray, np.ndarray] | None = None,
) -> float:
    """C = 1 - mean cost over ordered pairs of `src` nodes connected in `src` with L >= min length
    (`graph_kernels.path_costs`); NaN without such pairs.

    Pairs in row-major order (as np.nonzero lists them), so the mean adds the same numbers in the
    same order as over a mask of an (N, N) matrix.
    """
    e_s, l_s = src_und if src_und is not None else _undirected(src)
    e_d = dst_und[0] if dst_und is not None else _undirected(dst)[0]
    nodes2, edges2, len2, where = _snap(src.nodes, dst.nodes, e_d, cfg)
    cost = path_costs(
        _csr(src.num_nodes, e_s, l_s),
        _csr(len(nodes2), edges2, len2),
        where,
        cfg.apls_min_length,
        cfg.apls_unsnapped_all_pairs,
    )
    return 1.0 - float(cost.mean()) if len(cost) else float("nan")


def apls(gt: PointGraph, pred: PointGraph, cfg: PointLevelConfig) -> float:
    """APLS = harmonic mean of C1 (GT paths in the prediction) and C2 (the reverse); 0 if either <= 0 / NaN."""
    if gt.num_nodes == 0 or pred.num_nodes == 0:
        return 0.0
    und_g, und_p = _undirected(gt), _undirected(pred)
    c1, c2 = _path_score(gt, pred, cfg, und_g, und_p), _path_score(pred, gt, cfg, und_p, und_g)
    if not (c1 > 0 and c2 > 0):
        return 0.0
    return 2 * c1 * c2 / (c1 + c2)
