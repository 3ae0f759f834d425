"""Point-level graph metrics G-IoU, SDA, G-F1, T-F1, JT-F1 and APLS (CGNet semantics).

FROZEN REFERENCE: a verbatim copy of topogpt/metrics/functional/point_level.py at commit 705f607,
before the speed work (Python DFS per TOPO start, list-based sub-graph matching, np.unique(axis=0),
ball-query snapping). test_point_level_fast.py checks that the current code gives the same bits;
benchmarks/bench_metrics.py times it. Do not edit.

Definitions: docs/metrics.md, "Point level"; reference: CGNet's evaluator (XiaoMi/CGNet,
`projects/mmdet3d_plugin/datasets/topo_eval/`), which uses networkx, rtree and Python loops over point
pairs. Here graphs are arrays (nodes (N, 2), directed edges (E, 2)); distances use cKDTree and
broadcasting, shortest paths scipy.sparse.csgraph, the greedy one-to-one matcher runs as rounds of
"locally dominant" pairs (the same result as the sequential greedy for a strict order of the pairs).
The only Python loop left in the hot path is TOPO's depth-first search (per start node, over
integer adjacency lists), whose visiting order defines the metric.

Orders that CGNet leaves to hashing or rtree (and which can change a result on ties) are fixed:
nodes in first-occurrence order (lane by lane, point by point), edges grouped by source node in that
order, candidate pairs sorted by (squared distance, pred node, GT node).

Units: metres, except inside GEO / TOPO, which work on CGNet's decimetre keys int(10 x), int(10 y).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, fields, replace

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.spatial import cKDTree

from topogpt.data.scene.lane_graph import LaneGraph

#: Names of the metrics, in the order of `point_level_frame`'s output.
POINT_METRICS = ("G-IoU", "SDA", "G-F1", "T-F1", "JT-F1", "APLS")


@dataclass(frozen=True)
class PointLevelConfig:
    """Parameters of the point-level metrics; presets in `PRESETS`, any field settable by name.

    Attributes:
        bev_x: BEV box x range (metres); lane points are clipped (clamped) to it.
        bev_y: BEV box y range.
        iou_resolution: metres per pixel of the G-IoU raster.
        iou_width: line thickness, pixels (cv2.line, LINE_8).
        iou_image: (rows, cols) of the raster; None: the whole BEV box.
        iou_shift: shift coordinates so the BEV box starts at pixel 0 (False: CGNet's raw int(x), int(y)).
        sda_threshold: SDA match distance, metres.
        geo_window_x: GEO/TOPO window x range [lo, hi), metres; None: the BEV box.
        geo_window_y: GEO/TOPO window y range.
        interp_dist: GEO/TOPO edge interpolation step, metres.
        match_radius: GEO/TOPO node match radius (strict), metres.
        prop_dist: TOPO sub-graph depth, metres.
        topo_every: TOPO grows sub-graphs at every n-th accepted pair (0th, n-th, ...).
        directed: GEO/TOPO directed mode (one-way adjacency).
        apls_snap: APLS snapping distance node -> nearest edge, metres.
        apls_reuse: APLS reuses an edge endpoint within this distance of the projection, metres.
        apls_min_length: APLS path length below which a node pair is ignored, metres.
        sequential_junctions: CGNet's sequential endpoint averaging of predictions, which can lose
            an edge into a lane with two predecessors (reference quirk); False: average each junction.
        topo_nan_without_match: CGNet gives TOPO NaN (dropped from the mean) for a frame with
            predicted nodes but no match (reference quirk); False: 0.
    """

    bev_x: tuple[float, float] = (-52.0, 52.0)
    bev_y: tuple[float, float] = (-32.0, 32.0)
    iou_resolution: float = 1.0
    iou_width: int = 1
    iou_image: tuple[int, int] | None = None
    iou_shift: bool = True
    sda_threshold: float = 1.0
    geo_window_x: tuple[float, float] | None = None
    geo_window_y: tuple[float, float] | None = None
    interp_dist: float = 0.25
    match_radius: float = 0.5
    prop_dist: float = 8.0
    topo_every: int = 10
    directed: bool = True
    apls_snap: float = 0.5
    apls_reuse: float = 0.05
    apls_min_length: float = 5.0
    sequential_junctions: bool = False
    topo_nan_without_match: bool = False

    def __post_init__(self) -> None:
        for name in ("iou_resolution", "interp_dist", "match_radius", "prop_dist", "sda_threshold", "apls_snap"):
            if not getattr(self, name) > 0:
                raise ValueError(f"PointLevelConfig: {name} must be > 0, got {getattr(self, name)}")
        if self.iou_width < 1 or self.topo_every < 1:
            raise ValueError("PointLevelConfig: iou_width and topo_every must be >= 1")
        for name in ("bev_x", "bev_y"):
            lo, hi = getattr(self, name)
            if not lo < hi:
                raise ValueError(f"PointLevelConfig: {name} must be (lo, hi) with lo < hi, got {(lo, hi)}")


PRESETS: dict[str, PointLevelConfig] = {
    # docs/metrics.md defaults for the OpenLane-V2 BEV range.
    "openlanev2": PointLevelConfig(),
    # CGNet's evaluator: nuScenes 30 m x 60 m patch, image 30 x 60 px without offset, its quirks.
    "cgnet_reference": PointLevelConfig(
        bev_x=(-15.0, 15.0),
        bev_y=(-30.0, 30.0),
        iou_image=(30, 60),
        iou_shift=False,
        geo_window_x=(-15.0, 15.0),
        geo_window_y=(-30.0, 30.0),
        sequential_junctions=True,
        topo_nan_without_match=True,
    ),
}


def resolve_config(preset: str | PointLevelConfig = "openlanev2", **overrides) -> PointLevelConfig:
    """A preset by name (or a config) with some fields replaced."""
    if isinstance(preset, PointLevelConfig):
        cfg = preset
    elif preset in PRESETS:
        cfg = PRESETS[preset]
    else:
        raise ValueError(f"point-level metrics: unknown preset {preset!r} (choose from {sorted(PRESETS)})")
    known = {f.name for f in fields(PointLevelConfig)}
    bad = set(overrides) - known
    if bad:
        raise ValueError(f"point-level metrics: unknown parameter(s) {sorted(bad)}; known: {sorted(known)}")
    return replace(cfg, **overrides) if overrides else cfg


# ------------------------------------------------------------------------------ graphs from lanes
@dataclass
class PointGraph:
    """A lane graph as points: nodes (N, 2) float64 metres, directed edges (E, 2) int64, unique."""

    nodes: np.ndarray
    edges: np.ndarray

    @property
    def num_nodes(self) -> int:
        """N."""
        return int(len(self.nodes))


def _chain_and_merge(lanes: np.ndarray, extra_edges: np.ndarray) -> PointGraph:
    """Chain each lane's points, add `extra_edges` (flat point ids), merge exactly equal points.

    Merged nodes keep the first occurrence's place; self-loops (equal consecutive points) are
    dropped and duplicate edges kept once (first occurrence), so in / out adjacency is OR-ed.
    """
    m, k, _ = lanes.shape
    flat = lanes.reshape(m * k, 2)
    ids = np.arange(m * k).reshape(m, k)
    chain = np.stack([ids[:, :-1].ravel(), ids[:, 1:].ravel()], axis=1)
    edges = np.concatenate([chain, extra_edges.reshape(-1, 2)]).astype(np.int64)
    if len(flat) == 0:
        return PointGraph(np.zeros((0, 2)), np.zeros((0, 2), np.int64))
    _, first, inverse = np.unique(flat, axis=0, return_index=True, return_inverse=True)
    rank = np.empty(len(first), np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(len(first))
    node_of = rank[inverse.ravel()]  # flat point -> node, nodes in first-occurrence order
    nodes = flat[np.sort(first)]
    e = node_of[edges]
    e = e[e[:, 0] != e[:, 1]]
    if len(e):
        _, keep = np.unique(e, axis=0, return_index=True)
        e = e[np.sort(keep)]
    return PointGraph(nodes, e.reshape(-1, 2))


def _clip(graph: LaneGraph, cfg: PointLevelConfig) -> np.ndarray:
    lanes = graph.lanes.astype(np.float64)
    lanes[..., 0] = np.clip(lanes[..., 0], *cfg.bev_x)
    lanes[..., 1] = np.clip(lanes[..., 1], *cfg.bev_y)
    return lanes


def gt_point_graph(graph: LaneGraph, cfg: PointLevelConfig) -> PointGraph:
    """GT graph: clipped lane points chained; lane edges with mismatching endpoints repaired.

    A GT edge i -> j with end(i) != start(j) is repaired by reversing lane i when start(i) ==
    start(j), else lane j when end(i) == end(j) (CGNet fixes annotation direction the same way);
    if neither holds the edge becomes an explicit edge end(i) -> start(j).
    """
    lanes = _clip(graph, cfg)
    k = graph.num_points
    extra = []
    for i, j in graph.edges.tolist():  # loop over lane edges with a mismatch only
        if (lanes[i, -1] == lanes[j, 0]).all():
            continue
        if (lanes[i, 0] == lanes[j, 0]).all():
            lanes[i] = lanes[i, ::-1].copy()
        elif (lanes[i, -1] == lanes[j, -1]).all():
            lanes[j] = lanes[j, ::-1].copy()
        else:
            extra.append((i * k + k - 1, j * k))
    return _chain_and_merge(lanes, np.asarray(extra, np.int64).reshape(-1, 2))


def pred_point_graph(graph: LaneGraph, cfg: PointLevelConfig) -> PointGraph:
    """Predicted graph: junction endpoints averaged so connected lanes share a point, then chained.

    Default: every junction (the connected set of end(i) / start(j) linked by edges) gets the mean
    of its endpoints. `cfg.sequential_junctions`: CGNet's loop, lane by lane in index order,
    v = (end(i) + sum_{j in S} start(j)) / (|S| + 1) written into end(i) and every start(j); a lane
    with two predecessors then keeps only the later one's point, and the other edge is lost.
    """
    lanes = _clip(graph, cfg)
    m = graph.num_lanes
    e = graph.edges
    if len(e) and cfg.sequential_junctions:
        for i in range(m):
            succ = e[e[:, 0] == i, 1]
            if len(succ):
                v = (lanes[i, -1] + lanes[succ, 0].sum(axis=0)) / (len(succ) + 1)
                lanes[i, -1] = v
                lanes[succ, 0] = v
    elif len(e):
        # endpoint ids: start(j) = 2 j, end(i) = 2 i + 1
        a = coo_matrix((np.ones(len(e)), (2 * e[:, 0] + 1, 2 * e[:, 1])), shape=(2 * m, 2 * m))
        _, comp = connected_components(a, directed=False)
        ends = np.stack([lanes[:, 0], lanes[:, -1]], axis=1).reshape(2 * m, 2)  # (2M, 2)
        size = np.bincount(comp, minlength=comp.max() + 1)
        mean = np.stack([np.bincount(comp, ends[:, c]) for c in range(2)], axis=1) / size[:, None]
        linked = size[comp] > 1
        ends[linked] = mean[comp[linked]]
        ends = ends.reshape(m, 2, 2)
        lanes[:, 0], lanes[:, -1] = ends[:, 0], ends[:, 1]
    return _chain_and_merge(lanes, np.zeros((0, 2), np.int64))


# ------------------------------------------------------------------------------------------ G-IoU
def render_graph(graph: PointGraph, cfg: PointLevelConfig) -> np.ndarray:
    """uint8 raster of every edge drawn with cv2 (value 255, thickness `iou_width`, LINE_8)."""
    if cfg.iou_image is not None:
        shape = cfg.iou_image
    else:
        shape = (
            math.ceil((cfg.bev_y[1] - cfg.bev_y[0]) / cfg.iou_resolution),
            math.ceil((cfg.bev_x[1] - cfg.bev_x[0]) / cfg.iou_resolution),
        )
    im = np.zeros(shape, np.uint8)
    if len(graph.edges) == 0:
        return im
    xy = graph.nodes
    if cfg.iou_shift:
        xy = xy - np.array([cfg.bev_x[0], cfg.bev_y[0]])
    px = np.trunc(xy / cfg.iou_resolution).astype(np.int32)  # int() as CGNet: toward zero
    segs = px[graph.edges]  # (E, 2, 2)
    # One polylines call draws every 2-point segment exactly as cv2.line would.
    cv2.polylines(im, list(segs), isClosed=False, color=255, thickness=cfg.iou_width, lineType=cv2.LINE_8)
    return im


def graph_iou(gt: PointGraph, pred: PointGraph, cfg: PointLevelConfig) -> float:
    """|GT and pred| / (|GT or pred| + 1e-8) of the two rasters (0 when both are empty)."""
    a, b = render_graph(gt, cfg) > 0, render_graph(pred, cfg) > 0
    return float((a & b).sum() / (1e-8 + (a | b).sum()))


# -------------------------------------------------------------------------------------------- SDA
def _f1(p: float, r: float) -> float:
    return 0.0 if p == 0 or r == 0 else 2 * p * r / (p + r)


def _junctions(graph: PointGraph) -> np.ndarray:
    n = graph.num_nodes
    out_deg = np.bincount(graph.edges[:, 0], minlength=n)
    in_deg = np.bincount(graph.edges[:, 1], minlength=n)
    return graph.nodes[(out_deg >= 2) | (in_deg >= 2)]


def split_detection_accuracy(gt: PointGraph, pred: PointGraph, cfg: PointLevelConfig) -> float:
    """SDA: F1 of the Hungarian-matched split / merge nodes closer than `sda_threshold`.

    NaN without GT split / merge nodes (the frame is skipped); 0 when none is predicted.
    """
    g, p = _junctions(gt), _junctions(pred)
    if len(g) == 0:
        return float("nan")
    if len(p) == 0:
        return 0.0
    cost = np.linalg.norm(g[:, None, :] - p[None, :, :], axis=-1)
    rows, cols = linear_sum_assignment(cost)
    tp = int((cost[rows, cols] < cfg.sda_threshold).sum())
    return _f1(tp / len(p), tp / len(g))


# -------------------------------------------------------------------------------- GEO / TOPO
@dataclass
class _InterpGraph:
    """CGNet's interpolated neighbour-list graph as arrays (decimetres)."""

    pos: np.ndarray  # (N, 2) float64 decimetres, insertion order
    indptr: np.ndarray  # (N + 1,) CSR of the neighbour lists, list order kept
    indices: np.ndarray  # (A,)
    steps: np.ndarray  # (A,) length of every neighbour step, decimetres


def _neighbour_pairs(graph: PointGraph) -> np.ndarray:
    """CGNet `nx_to_geo_topo_format` + the unordered dedupe of `interpolateGraph` as key pairs.

    Returns:
        (L, 4) int64 rows (x1, y1, x2, y2) of decimetre keys, in CGNet's iteration order.
    """
    if len(graph.edges) == 0:
        return np.zeros((0, 4), np.int64)
    keys = np.trunc(graph.nodes * 10.0).astype(np.int64)  # int(x * 10), toward zero
    e = graph.edges[np.argsort(graph.edges[:, 0], kind="stable")]  # nx: grouped by source node
    pairs = np.concatenate([keys[e[:, 0]], keys[e[:, 1]]], axis=1)  # (E, 4)
    # dict keys k1 in first-appearance order, each key's neighbours in order, duplicates dropped
    src_key = pairs[:, :2]
    _, first_src, src_inv = np.unique(src_key, axis=0, return_index=True, return_inverse=True)
    src_rank = np.argsort(np.argsort(first_src, kind="stable"), kind="stable")[src_inv.ravel()]
    order = np.lexsort((np.arange(len(pairs)), src_rank))
    pairs = pairs[order]
    _, keep = np.unique(pairs, axis=0, return_index=True)
    pairs = pairs[np.sort(keep)]
    # each unordered pair once: drop (b, a) when (a, b) came earlier
    a, b = pairs[:, :2], pairs[:, 2:]
    swap = (a[:, 0] > b[:, 0]) | ((a[:, 0] == b[:, 0]) & (a[:, 1] > b[:, 1]))
    canon = np.where(swap[:, None], pairs[:, [2, 3, 0, 1]], pairs)
    _, keep = np.unique(canon, axis=0, return_index=True)
    return pairs[np.sort(keep)]


def interpolate_graph(graph: PointGraph, cfg: PointLevelConfig) -> _InterpGraph:
    """CGNet `interpolateGraph`: every edge cut into max(1, int(len / step)) pieces inside the window."""
    step = cfg.interp_dist * 10.0
    wx = np.asarray(cfg.geo_window_x or cfg.bev_x, dtype=np.float64) * 10.0
    wy = np.asarray(cfg.geo_window_y or cfg.bev_y, dtype=np.float64) * 10.0
    pairs = _neighbour_pairs(graph).astype(np.float64)
    empty = _InterpGraph(np.zeros((0, 2)), np.zeros(1, np.int64), np.zeros(0, np.int64), np.zeros(0))
    if len(pairs) == 0:
        return empty
    x1, y1, x2, y2 = pairs.T
    n_pts = np.maximum(2, (np.sqrt((x1 - x2) ** 2 + (y1 - y2) ** 2) / step).astype(np.int64) + 1)  # L
    n_pieces = n_pts - 1
    pair_of = np.repeat(np.arange(len(pairs)), n_pieces)
    start = np.concatenate([[0], np.cumsum(n_pieces)[:-1]])
    i = np.arange(len(pair_of)) - start[pair_of] + 1  # 1..L-1
    a = 1.0 - i / (n_pts[pair_of] - 1)
    x = x1[pair_of] * a + x2[pair_of] * (1 - a)
    y = y1[pair_of] * a + y2[pair_of] * (1 - a)
    first = i == 1
    px = np.where(first, x1[pair_of], np.roll(x, 1))
    py = np.where(first, y1[pair_of], np.roll(y, 1))

    def inside(u, v):
        return (u >= wx[0]) & (u < wx[1]) & (v >= wy[0]) & (v < wy[1])

    keep = inside(x, y) & inside(px, py)
    p1 = np.stack([px[keep], py[keep]], axis=1)
    p2 = np.stack([x[keep], y[keep]], axis=1)
    if len(p1) == 0:
        return empty
    # node insertion order: nk1, nk2, nk1, nk2, ... (first occurrence); -0.0 == 0.0 as in a dict
    seq = np.stack([p1, p2], axis=1).reshape(-1, 2) + 0.0
    _, first_occ, inv = np.unique(seq, axis=0, return_index=True, return_inverse=True)
    rank = np.empty(len(first_occ), np.int64)
    rank[np.argsort(first_occ, kind="stable")] = np.arange(len(first_occ))
    ids = rank[inv.ravel()].reshape(-1, 2)
    pos = seq[np.sort(first_occ)]
    src, dst = ids[:, 0], ids[:, 1]
    if not cfg.directed:
        # newgraph[nk1] gets nk2, then newgraph[nk2] gets nk1: interleave to keep the list order
        src, dst = np.stack([src, dst], axis=1).ravel(), np.stack([dst, src], axis=1).ravel()
    adj = np.stack([src, dst], axis=1)
    _, keep_adj = np.unique(adj, axis=0, return_index=True)
    adj = adj[np.sort(keep_adj)]
    order = np.argsort(adj[:, 0], kind="stable")
    adj = adj[order]
    indptr = np.concatenate([[0], np.cumsum(np.bincount(adj[:, 0], minlength=len(pos)))])
    d = pos[adj[:, 0]] - pos[adj[:, 1]]
    steps = np.sqrt(d[:, 0] ** 2 + d[:, 1] ** 2)
    return _InterpGraph(pos, indptr, adj[:, 1].copy(), steps)


def _candidate_pairs(pred_pos: np.ndarray, gt_pos: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """(pred, gt) index pairs with squared distance < radius^2, sorted by (d^2, pred, gt)."""
    if len(pred_pos) == 0 or len(gt_pos) == 0:
        z = np.zeros(0, np.int64)
        return z, z
    tree_p, tree_g = cKDTree(pred_pos), cKDTree(gt_pos)
    coo = tree_p.sparse_distance_matrix(tree_g, radius * (1 + 1e-9), output_type="coo_matrix")
    pi, gi = coo.row.astype(np.int64), coo.col.astype(np.int64)
    r = (gt_pos[gi, 0] - pred_pos[pi, 0]) ** 2 + (gt_pos[gi, 1] - pred_pos[pi, 1]) ** 2
    ok = r < radius * radius
    pi, gi, r = pi[ok], gi[ok], r[ok]
    order = np.lexsort((gi, pi, r))
    return pi[order], gi[order]


def greedy_one_to_one(a: np.ndarray, b: np.ndarray, max_rounds: int = 64) -> np.ndarray:
    """Sequential greedy matching of pairs given in priority order, without a loop over the pairs.

    A pair is accepted iff neither of its nodes was taken by an earlier accepted pair. Each round
    accepts every pair that comes first at both its nodes among the pairs still possible ("locally
    dominant"), which the sequential greedy accepts too; after `max_rounds` the rest runs
    sequentially (adversarial chains only).

    Args:
        a: (Q,) node ids on one side (any non-negative ints).
        b: (Q,) node ids on the other side.

    Returns:
        (Q,) bool, accepted pairs.
    """
    q = len(a)
    accepted = np.zeros(q, bool)
    if q == 0:
        return accepted
    _, a = np.unique(a, return_inverse=True)
    _, b = np.unique(b, return_inverse=True)
    used_a, used_b = np.zeros(a.max() + 1, bool), np.zeros(b.max() + 1, bool)
    alive = np.arange(q)
    for _ in range(max_rounds):
        if len(alive) == 0:
            return accepted
        fa = np.full(len(used_a), q)
        fb = np.full(len(used_b), q)
        fa[a[alive[::-1]]] = alive[::-1]  # first (lowest) alive pair of every node
        fb[b[alive[::-1]]] = alive[::-1]
        win = alive[(fa[a[alive]] == alive) & (fb[b[alive]] == alive)]
        accepted[win] = True
        used_a[a[win]] = True
        used_b[b[win]] = True
        alive = alive[~(used_a[a[alive]] | used_b[b[alive]])]
    for k in alive.tolist():
        if not used_a[a[k]] and not used_b[b[k]]:
            accepted[k] = used_a[a[k]] = used_b[b[k]] = True
    return accepted


def propagate(adj: tuple[list[int], list[int], list[float]], start: int, max_depth: float) -> list[int]:
    """CGNet `propagateByDistance`: the downstream sub-graph of `start` within `max_depth`.

    Depth-first with an explicit LIFO stack, neighbours pushed in list order, a node marked visited
    when popped, depth = summed step lengths along the DFS path, nodes at depth >= max_depth kept
    but not expanded.
    """
    indptr, indices, steps = adj  # CSR as Python lists: this loop is the one Python loop left
    visited = set()
    stack = [(start, 0.0)]
    while stack:
        cur, depth = stack.pop()
        visited.add(cur)
        if depth >= max_depth:
            continue
        for k in range(indptr[cur], indptr[cur + 1]):
            nei = indices[k]
            if nei not in visited:
                stack.append((nei, depth + steps[k]))
    return list(visited)


def _subgraph_match(
    starts: np.ndarray, pred_subs: list[list[int]], gt_subs: list[list[int]], pairs: tuple[np.ndarray, np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """Greedy matching of every (pred sub-graph, GT sub-graph) couple at once; returns (p, r) per couple."""
    pp, gg = pairs
    n_s = len(starts)
    size_p = np.array([len(s) for s in pred_subs], np.int64)
    size_g = np.array([len(s) for s in gt_subs], np.int64)
    sub_p = np.repeat(np.arange(n_s), size_p)
    node_p = np.concatenate([np.asarray(s, np.int64) for s in pred_subs]) if n_s else np.zeros(0, np.int64)
    sub_g = np.repeat(np.arange(n_s), size_g)
    node_g = np.concatenate([np.asarray(s, np.int64) for s in gt_subs]) if n_s else np.zeros(0, np.int64)
    matched = np.zeros(n_s, np.int64)
    if len(pp) and n_s:
        n_pred = int(max(pp.max(), node_p.max(initial=0))) + 1
        n_gt = int(max(gg.max(), node_g.max(initial=0))) + 1
        # CSR of the global candidate pairs by pred node (pairs keep their global rank)
        by_pred = np.argsort(pp, kind="stable")
        ptr = np.concatenate([[0], np.cumsum(np.bincount(pp, minlength=n_pred))])
        cnt = ptr[node_p + 1] - ptr[node_p]
        owner = np.repeat(np.arange(len(node_p)), cnt)
        offs = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        pair = by_pred[ptr[node_p][owner] + offs]  # global pair index
        s_of = sub_p[owner]
        gt_key = np.sort(sub_g * n_gt + node_g)
        key = s_of * n_gt + gg[pair]
        hit = np.searchsorted(gt_key, key)
        ok = (hit < len(gt_key)) & (gt_key[np.minimum(hit, len(gt_key) - 1)] == key)
        s_of, pair = s_of[ok], pair[ok]
        order = np.lexsort((pair, s_of))
        s_of, pair = s_of[order], pair[order]
        acc = greedy_one_to_one(s_of * n_pred + pp[pair], s_of * n_gt + gg[pair])
        matched = np.bincount(s_of[acc], minlength=n_s)
    return matched / np.maximum(size_p, 1), matched / np.maximum(size_g, 1)


def geo_topo(gt: PointGraph, pred: PointGraph, cfg: PointLevelConfig) -> tuple[float, float, float]:
    """(G-F1, T-F1, JT-F1) of CGNet's GEO / TOPO / JTOPO.

    NaN for all three without GT nodes (CGNet divides by zero there); (0, 0, 0) without predicted
    nodes (CGNet's early return); JT-F1 NaN when no accepted pair sits on a GT split point.
    """
    gi_, pi_ = interpolate_graph(gt, cfg), interpolate_graph(pred, cfg)
    n_g, n_p = len(gi_.pos), len(pi_.pos)
    nan = float("nan")
    if n_p == 0:
        return (0.0, 0.0, 0.0) if n_g else (nan, nan, nan)
    if n_g == 0:
        return nan, nan, nan
    radius = cfg.match_radius * 10.0
    pp, gg = _candidate_pairs(pi_.pos, gi_.pos, radius)
    acc = greedy_one_to_one(pp, gg)
    mp, mg = pp[acc], gg[acc]  # accepted pairs in acceptance order
    matched = len(mp)
    geo_p, geo_r = matched / n_p, matched / n_g
    out_deg = np.diff(gi_.indptr)
    topo_sel = np.arange(0, matched, cfg.topo_every)
    junction_sel = np.flatnonzero(out_deg[mg] > 1)
    sel = np.union1d(topo_sel, junction_sel)
    adj_p = (pi_.indptr.tolist(), pi_.indices.tolist(), pi_.steps.tolist())
    adj_g = (gi_.indptr.tolist(), gi_.indices.tolist(), gi_.steps.tolist())
    depth = cfg.prop_dist * 10.0
    pred_subs = [propagate(adj_p, s, depth) for s in mp[sel].tolist()]
    gt_subs = [propagate(adj_g, s, depth) for s in mg[sel].tolist()]
    p_sub, r_sub = _subgraph_match(sel, pred_subs, gt_subs, (pp, gg))
    is_topo = np.isin(sel, topo_sel)
    is_junction = np.isin(sel, junction_sel)

    def scaled_f1(mask: np.ndarray, empty: float) -> float:
        if not mask.any():
            return empty
        return _f1(geo_p * float(p_sub[mask].mean()), geo_r * float(r_sub[mask].mean()))

    topo_empty = nan if cfg.topo_nan_without_match else 0.0
    return _f1(geo_p, geo_r), scaled_f1(is_topo, topo_empty), scaled_f1(is_junction, nan)


# ------------------------------------------------------------------------------------------- APLS
def _undirected(graph: PointGraph) -> tuple[np.ndarray, np.ndarray]:
    """Unique undirected edges (E', 2) with u < v and their lengths."""
    if len(graph.edges) == 0:
        return np.zeros((0, 2), np.int64), np.zeros(0)
    e = np.sort(graph.edges, axis=1)
    e = np.unique(e, axis=0)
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
    a, b = nodes[edges[:, 0]], nodes[edges[:, 1]]  # (E, 2)
    ab = b - a
    den = (ab**2).sum(1)
    # Candidate (point, edge) pairs from a KD-tree: a point within `apls_snap` of a segment lies within
    # half its length + `apls_snap` of its midpoint. Exact distances for the candidates only.
    half = np.sqrt(den) / 2
    tree = cKDTree(points)
    near = tree.query_ball_point((a + b) / 2, half + cfg.apls_snap + 1e-9)
    cnt = np.fromiter((len(x) for x in near), np.int64, len(near))
    ce = np.repeat(np.arange(len(edges)), cnt)  # candidate edge
    cq = np.fromiter((i for x in near for i in x), np.int64, int(cnt.sum()))  # candidate point
    if len(cq) == 0:
        length = np.sqrt(den)
        return nodes, edges, length, where
    ap = points[cq] - a[ce]
    t = np.clip(np.divide((ap * ab[ce]).sum(-1), den[ce], out=np.zeros(len(cq)), where=den[ce] > 0), 0.0, 1.0)
    proj = a[ce] + t[:, None] * ab[ce]
    dist = np.linalg.norm(points[cq] - proj, axis=1)
    order = np.lexsort((ce, dist, cq))  # per point: nearest edge first (lowest edge index on ties)
    first = order[np.flatnonzero(np.append(True, cq[order][1:] != cq[order][:-1]))]
    q = cq[first]
    best = np.zeros(len(points), np.int64)
    t_b = np.zeros(len(points))
    proj_b = np.zeros((len(points), 2))
    d_b = np.full(len(points), np.inf)
    best[q], t_b[q], proj_b[q], d_b[q] = ce[first], t[first], proj[first], dist[first]
    ok = d_b <= cfg.apls_snap
    ea, eb = edges[best, 0], edges[best, 1]
    near_a = np.linalg.norm(proj_b - nodes[ea], axis=1) <= cfg.apls_reuse
    near_b = np.linalg.norm(proj_b - nodes[eb], axis=1) <= cfg.apls_reuse
    where[ok & near_a] = ea[ok & near_a]
    where[ok & ~near_a & near_b] = eb[ok & ~near_a & near_b]
    # A node of the graph within `apls_reuse` wins over any edge: with clipped lanes, border
    # segments overlap, and splitting another lane's edge under an existing node would cut paths.
    d_node, nearest = cKDTree(nodes).query(points)
    on_node = ok & (d_node <= cfg.apls_reuse)
    where[on_node] = nearest[on_node]
    split = np.flatnonzero(ok & ~near_a & ~near_b & ~on_node)
    new_nodes = proj_b[split]
    where[split] = n + np.arange(len(split))
    nodes2 = np.concatenate([nodes, new_nodes])
    keep_edge = np.ones(len(edges), bool)
    keep_edge[best[split]] = False
    # each split edge becomes a chain a - new points (sorted by t) - b
    order = np.lexsort((t_b[split], best[split]))
    s_edge, s_node = best[split][order], where[split][order]
    first = np.ones(len(order), bool)
    first[1:] = s_edge[1:] != s_edge[:-1]
    last = np.ones(len(order), bool)
    last[:-1] = s_edge[1:] != s_edge[:-1]
    prev = np.where(first, edges[s_edge, 0], np.roll(s_node, 1))
    chain = [np.stack([prev, s_node], axis=1), np.stack([s_node[last], edges[s_edge[last], 1]], axis=1)]
    edges2 = np.concatenate([edges[keep_edge], *chain])
    length2 = np.linalg.norm(nodes2[edges2[:, 0]] - nodes2[edges2[:, 1]], axis=1)
    return nodes2, edges2, length2, where


def _shortest(n: int, edges: np.ndarray, length: np.ndarray, sources: np.ndarray) -> np.ndarray:
    """(S, n) shortest path lengths on the undirected weighted graph (inf if unreachable)."""
    if len(sources) == 0:
        return np.zeros((0, n))
    # zero-length edges would vanish from a sparse matrix: keep them as the smallest positive weight
    w = np.maximum(length, np.finfo(np.float64).tiny)
    m = coo_matrix((w, (edges[:, 0], edges[:, 1])), shape=(n, n)).tocsr()
    return dijkstra(m, directed=False, indices=sources)


def _path_score(src: PointGraph, dst: PointGraph, cfg: PointLevelConfig) -> float:
    """C = 1 - mean cost over ordered pairs of `src` nodes connected in `src` with L >= min length."""
    e_s, l_s = _undirected(src)
    n = src.num_nodes
    d_src = _shortest(n, e_s, l_s, np.arange(n))  # (N, N)
    s_idx, t_idx = np.nonzero(np.isfinite(d_src) & (d_src >= cfg.apls_min_length))
    s_idx, t_idx = s_idx[s_idx != t_idx], t_idx[s_idx != t_idx]
    if len(s_idx) == 0:
        return float("nan")
    e_d, _ = _undirected(dst)
    nodes2, edges2, len2, where = _snap(src.nodes, dst.nodes, e_d, cfg)
    snapped = np.unique(where[where >= 0])
    d_dst = _shortest(len(nodes2), edges2, len2, snapped)  # (S, N2)
    row = np.searchsorted(snapped, where)
    l_gt = d_src[s_idx, t_idx]
    ok = (where[s_idx] >= 0) & (where[t_idx] >= 0)
    l_pred = np.full(len(s_idx), np.inf)
    l_pred[ok] = d_dst[row[s_idx[ok]], where[t_idx[ok]]]
    cost = np.where(np.isfinite(l_pred), np.minimum(1.0, np.abs(l_gt - l_pred) / l_gt), 1.0)
    return 1.0 - float(cost.mean())


def apls(gt: PointGraph, pred: PointGraph, cfg: PointLevelConfig) -> float:
    """APLS = harmonic mean of C1 (GT paths in the prediction) and C2 (the reverse); 0 if either <= 0 / NaN."""
    if gt.num_nodes == 0 or pred.num_nodes == 0:
        return 0.0
    c1, c2 = _path_score(gt, pred, cfg), _path_score(pred, gt, cfg)
    if not (c1 > 0 and c2 > 0):
        return 0.0
    return 2 * c1 * c2 / (c1 + c2)


# ---------------------------------------------------------------------------------------- frames
def point_level_frame(pred: LaneGraph, target: LaneGraph, cfg: PointLevelConfig) -> np.ndarray:
    """The six metrics of one frame in `POINT_METRICS` order (NaN = frame skipped for that metric)."""
    g, p = gt_point_graph(target, cfg), pred_point_graph(pred, cfg)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        geo, topo, jtopo = geo_topo(g, p, cfg)
    return np.array([graph_iou(g, p, cfg), split_detection_accuracy(g, p, cfg), geo, topo, jtopo, apls(g, p, cfg)])


def point_level_compute(sums: np.ndarray, counts: np.ndarray) -> dict[str, float]:
    """NaN-skipping mean over frames from per-metric sums and counts (NaN where no frame counts)."""
    means = np.divide(sums, counts, out=np.full(len(POINT_METRICS), np.nan), where=counts > 0)
    return {name: float(v) for name, v in zip(POINT_METRICS, means, strict=False)}


def point_level_metrics(
    preds: Sequence[LaneGraph], targets: Sequence[LaneGraph], preset: str | PointLevelConfig = "openlanev2", **params
) -> dict[str, float]:
    """G-IoU, SDA, G-F1, T-F1, JT-F1, APLS: per frame, then the NaN-skipping mean over frames (as CGNet).

    Args:
        preds: predicted LaneGraphs.
        targets: GT LaneGraphs, one per prediction.
        preset: "openlanev2" (docs/metrics.md defaults) or "cgnet_reference" (CGNet's parameters and quirks).
        **params: any `PointLevelConfig` field, overriding the preset.

    Returns:
        dict of fractions in [0, 1] (NaN for a metric no frame defines).
    """
    from topogpt.metrics.functional.lane_level import check_pairs

    check_pairs(preds, targets, "point_level_metrics")
    cfg = resolve_config(preset, **params)
    vals = np.array([point_level_frame(p, t, cfg) for p, t in zip(preds, targets, strict=False)]).reshape(
        -1, len(POINT_METRICS)
    )
    return point_level_compute(np.nansum(vals, axis=0), (~np.isnan(vals)).sum(axis=0).astype(np.float64))
