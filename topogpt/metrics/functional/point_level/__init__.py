"""Point-level graph metrics G-IoU, SDA, G-F1, T-F1, JT-F1 and APLS (CGNet semantics).

Definitions: docs/metrics.md, "Point level"; reference: CGNet's evaluator (XiaoMi/CGNet,
`projects/mmdet3d_plugin/datasets/topo_eval/`), which uses networkx, rtree and Python loops over point
pairs. Here graphs are arrays (nodes (N, 2), directed edges (E, 2)), and the loops that cannot be
vectorised (shortest paths, TOPO's depth-first sub-graphs, whose visiting order defines the metric,
the greedy matchings, the cell grids of snapping and matching, CGNet's interpolation) are compiled
with numba, each the sequential definition; `propagate` is the DFS's definition in Python.
tests/unit/metrics/reference_point_level.py keeps the first implementation, and the tests check
that both give the same bits.

Orders that CGNet leaves to hashing or rtree (and which can change a result on ties) are fixed:
nodes in first-occurrence order (lane by lane, point by point), edges grouped by source node in that
order, candidate pairs sorted by (squared distance, pred node, GT node).

Units: metres, except inside GEO / TOPO, which work on CGNet's decimetre keys int(10 x), int(10 y).

Layout: `config` (PointLevelConfig, PRESETS, resolve_config), `graphs` (point graphs from lanes,
G-IoU, SDA), `matching` (interpolation, candidate pairs, greedy matching, sub-graph matching),
`apls_metric` (APLS), `graph_kernels` / `grid_kernels` (the compiled loops); imports run one way,
config <- graphs <- matching <- apls_metric <- this package, the kernels below all of them. TOPO's
sub-graph propagation and `geo_topo` stay here. Every name of the former single module
`point_level.py` is still an attribute of this package.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import numpy as np

from topogpt.data.scene.lane_graph import LaneGraph
from topogpt.metrics.functional.point_level.apls_metric import _path_score as _path_score
from topogpt.metrics.functional.point_level.apls_metric import _snap as _snap
from topogpt.metrics.functional.point_level.apls_metric import _undirected as _undirected
from topogpt.metrics.functional.point_level.apls_metric import apls
from topogpt.metrics.functional.point_level.config import PRESETS, PointLevelConfig, resolve_config
from topogpt.metrics.functional.point_level.graph_kernels import dfs_subgraphs
from topogpt.metrics.functional.point_level.graphs import (
    PointGraph,
    _f1,
    graph_iou,
    gt_point_graph,
    pred_point_graph,
    render_graph,
    split_detection_accuracy,
)
from topogpt.metrics.functional.point_level.graphs import _chain_and_merge as _chain_and_merge
from topogpt.metrics.functional.point_level.graphs import _clip as _clip
from topogpt.metrics.functional.point_level.graphs import _first_occurrence as _first_occurrence
from topogpt.metrics.functional.point_level.graphs import _junctions as _junctions
from topogpt.metrics.functional.point_level.matching import (
    _candidate_pairs,
    _InterpGraph,
    _subgraph_match,
    greedy_one_to_one,
    interpolate_graph,
    rtree_order,
)
from topogpt.metrics.functional.point_level.matching import _neighbour_pairs as _neighbour_pairs

__all__ = [
    "POINT_METRICS",
    "PRESETS",
    "PointGraph",
    "PointLevelConfig",
    "apls",
    "compile_kernels",
    "geo_topo",
    "graph_iou",
    "greedy_one_to_one",
    "gt_point_graph",
    "interpolate_graph",
    "point_level_compute",
    "point_level_frame",
    "point_level_metrics",
    "pred_point_graph",
    "propagate",
    "propagate_all",
    "render_graph",
    "resolve_config",
    "split_detection_accuracy",
]

#: Names of the metrics, in the order of `point_level_frame`'s output.
POINT_METRICS = ("G-IoU", "SDA", "G-F1", "T-F1", "JT-F1", "APLS")


# ----------------------------------------------- GEO / TOPO: sub-graph propagation and the metric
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


def propagate_all(adj: _InterpGraph, starts: np.ndarray, max_depth: float) -> tuple[np.ndarray, np.ndarray]:
    """`propagate` from every start (compiled: `graph_kernels.dfs_subgraphs`), each sub-graph's set once.

    Returns:
        (ptr (S + 1,), nodes): start i's sub-graph is nodes[ptr[i]:ptr[i + 1]].
    """
    return dfs_subgraphs(adj.indptr, adj.indices, adj.steps, np.asarray(starts, np.int64), float(max_depth))


def _cgnet_set_order(adj: tuple[list, list, list], keys: list, index: dict, start: int, max_depth: float) -> list[int]:
    """`propagate` with CGNet's Python set of node tuples: the sub-graph's nodes in `list(visited)` order.

    CGNet's TOPO matcher breaks distance ties in the iteration order of this set, which depends on
    the tuples' hashes and the order they were added (the DFS pops), so the same set is built here.
    `keys`: node tuples by node index; `index`: node tuple -> node index (the graph's, built once).
    """
    indptr, indices, steps = adj
    visited: set = set()
    stack = [(start, 0.0)]
    while stack:
        cur, depth = stack.pop()
        visited.add(keys[cur])
        if depth >= max_depth:
            continue
        for k in range(indptr[cur], indptr[cur + 1]):
            if keys[indices[k]] not in visited:
                stack.append((indices[k], depth + steps[k]))
    return [index[key] for key in visited]


def _cgnet_subgraph_match(
    pi_: _InterpGraph, gi_: _InterpGraph, starts_p: np.ndarray, starts_g: np.ndarray, depth: float, radius: float
) -> tuple[np.ndarray, np.ndarray]:
    """CGNet's `propagateByDistance` + `match` for every selected pair: (p, r) per pair.

    Per pair: both sub-graphs in CGNet's set order; candidate pairs (GT sub node i, pred sub node n)
    closer than `radius`, ordered by (squared distance, i, n in the rtree order of the pred sub-graph),
    then the greedy one-to-one matching. One Python DFS per selected pair, as CGNet.
    """
    adj_p = (pi_.indptr.tolist(), pi_.indices.tolist(), pi_.steps.tolist())
    adj_g = (gi_.indptr.tolist(), gi_.indices.tolist(), gi_.steps.tolist())
    keys_p, keys_g = [tuple(r) for r in pi_.pos.tolist()], [tuple(r) for r in gi_.pos.tolist()]
    index_p, index_g = {k: i for i, k in enumerate(keys_p)}, {k: i for i, k in enumerate(keys_g)}
    p_out, r_out = np.zeros(len(starts_p)), np.zeros(len(starts_p))
    for q, (a, b) in enumerate(zip(starts_p.tolist(), starts_g.tolist(), strict=True)):
        n1 = np.asarray(_cgnet_set_order(adj_p, keys_p, index_p, a, depth), np.int64)
        n2 = np.asarray(_cgnet_set_order(adj_g, keys_g, index_g, b, depth), np.int64)
        pos1, pos2 = pi_.pos[n1], gi_.pos[n2]
        r = (pos1[None, :, 0] - pos2[:, None, 0]) ** 2 + (pos1[None, :, 1] - pos2[:, None, 1]) ** 2
        ii, nn = np.nonzero(r < radius * radius)
        order = np.lexsort((rtree_order(pos1)[nn], ii, r[ii, nn]))
        m = int(greedy_one_to_one(ii[order], nn[order], dense=True).sum())
        p_out[q], r_out[q] = m / len(n1), m / len(n2)
    return p_out, r_out


def geo_topo(gt: PointGraph, pred: PointGraph, cfg: PointLevelConfig) -> tuple[float, float, float]:
    """(G-F1, T-F1, JT-F1) of CGNet's GEO / TOPO / JTOPO.

    (0, 0, 0) without predicted nodes (CGNet's early return), except NaN when there are no GT nodes
    either (unless `cfg.geo_zero_without_pred`: 0 as CGNet); NaN for all three with predicted but
    no GT nodes (CGNet raises ZeroDivisionError there); JT-F1 NaN when no accepted pair sits on a
    GT split point.
    """
    gi_, pi_ = interpolate_graph(gt, cfg), interpolate_graph(pred, cfg)
    n_g, n_p = len(gi_.pos), len(pi_.pos)
    nan = float("nan")
    if n_p == 0:
        return (0.0, 0.0, 0.0) if n_g or cfg.geo_zero_without_pred else (nan, nan, nan)
    if n_g == 0:
        return nan, nan, nan
    radius = cfg.match_radius * 10.0
    pp, gg = _candidate_pairs(pi_.pos, gi_.pos, radius, rtree_order(gi_.pos) if cfg.cgnet_graphs else None)
    acc = greedy_one_to_one(pp, gg, dense=True)
    mp, mg = pp[acc], gg[acc]  # accepted pairs in acceptance order
    matched = len(mp)
    geo_p, geo_r = matched / n_p, matched / n_g
    at_junction = np.diff(gi_.indptr)[mg] > 1
    every = np.zeros(matched, bool)
    every[:: cfg.topo_every] = True
    sel = np.flatnonzero(every | at_junction)  # every topo_every-th accepted pair, and those at GT forks
    depth = cfg.prop_dist * 10.0
    is_topo, is_junction = every[sel], at_junction[sel]

    def scaled_f1(mask: np.ndarray, empty: float) -> float:
        if not mask.any():
            return empty
        return _f1(geo_p * float(p_sub[mask].mean()), geo_r * float(r_sub[mask].mean()))

    topo_empty = nan if cfg.topo_nan_without_match else 0.0
    if cfg.cgnet_graphs:
        p_sub, r_sub = _cgnet_subgraph_match(pi_, gi_, mp[sel], mg[sel], depth, radius)
        return _f1(geo_p, geo_r), scaled_f1(is_topo, topo_empty), scaled_f1(is_junction, nan)
    sub_p = propagate_all(pi_, mp[sel], depth)
    sub_g = propagate_all(gi_, mg[sel], depth)
    p_sub, r_sub = _subgraph_match(sub_p, sub_g, (pp, gg), n_p, n_g)
    return _f1(geo_p, geo_r), scaled_f1(is_topo, topo_empty), scaled_f1(is_junction, nan)


# ---------------------------------------------------------------------------------------- frames
def point_level_frame(pred: LaneGraph, target: LaneGraph, cfg: PointLevelConfig) -> np.ndarray:
    """The six metrics of one frame in `POINT_METRICS` order (NaN = frame skipped for that metric)."""
    g, p = gt_point_graph(target, cfg), pred_point_graph(pred, cfg)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        geo, topo, jtopo = geo_topo(g, p, cfg)
    return np.array([graph_iou(g, p, cfg), split_detection_accuracy(g, p, cfg), geo, topo, jtopo, apls(g, p, cfg)])


def compile_kernels() -> None:
    """Compile the point level's numba kernels, or load them from numba's cache beside the modules: one
    built-in scene scored against a shifted copy of itself with each preset's code path. The first call
    after an install takes about 30 s on a 2-core CPU (`scripts/setup.sh` makes it), later ones under 1 s.
    """
    from topogpt.data.scene.examples import example_graphs

    g = example_graphs()[0]
    moved = LaneGraph(g.lanes + np.float32(0.3), g.edges, name=g.name)
    for preset in ("openlanev2", "cgnet_reference"):
        point_level_frame(moved, g, PRESETS[preset])
    point_level_frame(moved, g, resolve_config(directed=False))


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
        preset: "openlanev2" (docs/metrics.md defaults), "cgnet_reference" (CGNet's evaluator code) or
            "cgnet_nuscenes" (the same after CGNet's nuScenes crop).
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
