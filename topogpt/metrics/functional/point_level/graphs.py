"""Lane graphs as point graphs, and the two raster / junction metrics: `PointGraph` (nodes (N, 2)
metres, unique directed edges (E, 2)), exact row de-duplication in first-occurrence order
(`_first_occurrence`), lane chaining with merging of equal points, the GT graph (`gt_point_graph`,
lane directions repaired) and the predicted graph (`pred_point_graph`, junction endpoints averaged),
G-IoU (`render_graph`, `graph_iou`) and SDA (`split_detection_accuracy`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from topogpt.data.scene.lane_graph import LaneGraph
from topogpt.metrics.functional.point_level.config import PointLevelConfig
from topogpt.metrics.functional.point_level.grid_kernels import first_occurrence


# ------------------------------------------------------------------------- row de-duplication
def _row_keys(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Two int64 halves of one key per row with the rows' equality (-0.0 == 0.0, as np.unique), and
    the rows equal to no other (NaN): packed integers for integer rows whose ranges fit, the bits of
    both coordinates for 2-column float rows."""
    rows = np.ascontiguousarray(rows)
    n = len(rows)
    if rows.dtype.kind in "iu":
        lo = rows.min(axis=0)
        span = (rows.max(axis=0) - lo + 1).astype(np.float64)
        if float(np.prod(span)) < 2.0**62:
            key = np.zeros(n, np.int64)
            for c in range(rows.shape[1]):
                key = key * int(span[c]) + (rows[:, c] - lo[c])
            return key, np.zeros(n, np.int64), np.zeros(n, bool)
    if rows.dtype == np.float64 and rows.shape[1] == 2:
        bits = np.ascontiguousarray(rows + 0.0).view(np.int64)
        return bits[:, 0].copy(), bits[:, 1].copy(), np.isnan(rows).any(axis=1)
    raise TypeError(f"_row_keys: unsupported rows {rows.dtype} {rows.shape}")


def _first_occurrence(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Equal rows grouped in first-occurrence order (np.unique(axis=0) re-ranked by first index).

    Returns:
        (first (G,) sorted indices of every group's first row, group (N,) of every row in 0..G-1).
    """
    if len(rows) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return first_occurrence(*_row_keys(rows))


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


def _chain_and_merge(lanes: np.ndarray, extra_edges: np.ndarray, cgnet: bool = False) -> PointGraph:
    """Chain each lane's points, add `extra_edges` (flat point ids), merge exactly equal points.

    Merged nodes keep the first occurrence's place; duplicate edges are kept once, so in / out
    adjacency is OR-ed. Default: self-loops (equal consecutive points) are dropped and edges keep
    their first-occurrence order. `cgnet` (CGNet's adjacency matrix made a networkx DiGraph):
    self-loops are kept and edges are ordered by (source, target) node.
    """
    m, k, _ = lanes.shape
    flat = lanes.reshape(m * k, 2)
    ids = np.arange(m * k).reshape(m, k)
    chain = np.stack([ids[:, :-1].ravel(), ids[:, 1:].ravel()], axis=1)
    edges = np.concatenate([chain, extra_edges.reshape(-1, 2)]).astype(np.int64)
    if len(flat) == 0:
        return PointGraph(np.zeros((0, 2)), np.zeros((0, 2), np.int64))
    first, node_of = _first_occurrence(flat)  # flat point -> node, nodes in first-occurrence order
    nodes = flat[first]
    e = node_of[edges]
    if cgnet:
        n = len(nodes)
        key = np.unique(e[:, 0] * n + e[:, 1])  # row-major, as networkx lists a matrix's edges
        return PointGraph(nodes, np.stack([key // n, key % n], axis=1))
    e = e[e[:, 0] != e[:, 1]]
    if len(e):
        e = e[_first_occurrence(e)[0]]
    return PointGraph(nodes, e.reshape(-1, 2))


def _clip(graph: LaneGraph, cfg: PointLevelConfig) -> np.ndarray:
    """The lane points as float64 (their float32 values), clamped into the BEV box when `cfg.clamp`."""
    lanes = graph.lanes.astype(np.float64)
    if cfg.clamp:
        lanes[..., 0] = np.clip(lanes[..., 0], *cfg.bev.x_range)
        lanes[..., 1] = np.clip(lanes[..., 1], *cfg.bev.y_range)
    return lanes


def gt_point_graph(graph: LaneGraph, cfg: PointLevelConfig) -> PointGraph:
    """GT graph: lane points chained (clamped when `cfg.clamp`); lane edges with mismatching ends repaired.

    Default: a GT edge i -> j with end(i) != start(j) is repaired by reversing lane i when
    start(i) == start(j), else lane j when end(i) == end(j); if neither holds the edge becomes an
    explicit edge end(i) -> start(j). `cfg.cgnet_graphs` (CGNet's `get_graph_gt`): edges visited in
    (i, j) order; when end(i) and start(j) differ in both coordinates, lane i is reversed if
    start(i) == start(j), else lane j; no edge is added, so an edge that still mismatches is lost.
    """
    lanes = _clip(graph, cfg)
    k = graph.num_points
    e = graph.edges
    if cfg.cgnet_graphs:
        e = e[np.lexsort((e[:, 1], e[:, 0]))] if len(e) else e
        bad = (lanes[e[:, 0], -1] != lanes[e[:, 1], 0]).all(axis=1)
    else:
        bad = (lanes[e[:, 0], -1] != lanes[e[:, 1], 0]).any(axis=1)
    extra = []
    # A repair changes later checks: visit the edges in order from the first mismatch (usually none).
    for i, j in e[np.argmax(bad) :].tolist() if bad.any() else ():
        if cfg.cgnet_graphs:
            if (lanes[i, -1] != lanes[j, 0]).all():
                if (lanes[i, 0] == lanes[j, 0]).all():
                    lanes[i] = lanes[i, ::-1].copy()
                else:
                    lanes[j] = lanes[j, ::-1].copy()
            continue
        if (lanes[i, -1] == lanes[j, 0]).all():
            continue
        if (lanes[i, 0] == lanes[j, 0]).all():
            lanes[i] = lanes[i, ::-1].copy()
        elif (lanes[i, -1] == lanes[j, -1]).all():
            lanes[j] = lanes[j, ::-1].copy()
        else:
            extra.append((i * k + k - 1, j * k))
    return _chain_and_merge(lanes, np.asarray(extra, np.int64).reshape(-1, 2), cfg.cgnet_graphs)


def _sequential_junctions_float32(lanes: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """CGNet's decoder loop on float32 tensors (torch, as CGNet): the same sums in the same order."""
    import torch

    pts = torch.from_numpy(lanes.astype(np.float32))
    e = edges[np.lexsort((edges[:, 1], edges[:, 0]))]
    starts = np.searchsorted(e[:, 0], np.arange(len(lanes) + 1))
    for i in np.unique(e[:, 0]).tolist():
        conn = torch.from_numpy(e[starts[i] : starts[i + 1], 1])
        val = (pts[i][-1] + pts[conn][:, 0, :].sum(0)) / (len(conn) + 1)
        pts[i][-1] = val
        pts[conn, 0] = val
    return pts.numpy().astype(np.float64)


def pred_point_graph(graph: LaneGraph, cfg: PointLevelConfig) -> PointGraph:
    """Predicted graph: junction endpoints averaged so connected lanes share a point, then chained.

    Default: every junction (the connected set of end(i) / start(j) linked by edges) gets the mean
    of its endpoints. `cfg.sequential_junctions`: CGNet's loop, lane by lane in index order,
    v = (end(i) + sum_{j in S} start(j)) / (|S| + 1) written into end(i) and every start(j); a lane
    with two predecessors then keeps only the later one's point, and the other edge is lost. With
    `cfg.cgnet_graphs` that loop runs in float32 with torch's sums, exactly as CGNet's decoder.
    """
    lanes = _clip(graph, cfg)
    m = graph.num_lanes
    e = graph.edges
    if len(e) and cfg.sequential_junctions and cfg.cgnet_graphs:
        lanes = _sequential_junctions_float32(lanes, e)
    elif len(e) and cfg.sequential_junctions:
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
    return _chain_and_merge(lanes, np.zeros((0, 2), np.int64), cfg.cgnet_graphs)


# ------------------------------------------------------------------------------------------ G-IoU
def render_graph(graph: PointGraph, cfg: PointLevelConfig) -> np.ndarray:
    """uint8 raster of every edge drawn with cv2 (value 255, thickness `iou_width`, LINE_8)."""
    if cfg.iou_image is not None:
        shape = cfg.iou_image
    else:
        shape = (
            math.ceil((cfg.bev.y_range[1] - cfg.bev.y_range[0]) / cfg.iou_resolution),
            math.ceil((cfg.bev.x_range[1] - cfg.bev.x_range[0]) / cfg.iou_resolution),
        )
    im = np.zeros(shape, np.uint8)
    if len(graph.edges) == 0:
        return im
    xy = graph.nodes
    if cfg.iou_shift:
        xy = xy - np.array([cfg.bev.x_range[0], cfg.bev.y_range[0]])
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
    if cfg.cgnet_graphs:  # CGNet's positions are float32 arrays, and so are its distances
        g, p = g.astype(np.float32), p.astype(np.float32)
    cost = np.linalg.norm(g[:, None, :] - p[None, :, :], axis=-1)
    rows, cols = linear_sum_assignment(cost)
    tp = int((cost[rows, cols] < cfg.sda_threshold).sum())
    return _f1(tp / len(p), tp / len(g))
