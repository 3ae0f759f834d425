"""Point-level graph metrics G-IoU, SDA, G-F1, T-F1, JT-F1 and APLS (CGNet semantics).

Definitions: docs/metrics.md, "Point level"; reference: CGNet's evaluator (XiaoMi/CGNet,
`projects/mmdet3d_plugin/datasets/topo_eval/`), which uses networkx, rtree and Python loops over point
pairs. Here graphs are arrays (nodes (N, 2), directed edges (E, 2)); distances use cKDTree and
broadcasting, shortest paths scipy.sparse.csgraph, the greedy one-to-one matcher runs as rounds of
"locally dominant" pairs (the same result as the sequential greedy for a strict order of the pairs).
TOPO's depth-first sub-graphs (whose visiting order defines the metric) grow for all start nodes
at once: a vectorised tree walk where no two paths meet, else a lock-step DFS (`propagate_all`);
`propagate` is the sequential definition. tests/unit/metrics/reference_point_level.py keeps the
earlier per-start implementation, and the tests check that both give the same bits.

Orders that CGNet leaves to hashing or rtree (and which can change a result on ties) are fixed:
nodes in first-occurrence order (lane by lane, point by point), edges grouped by source node in that
order, candidate pairs sorted by (squared distance, pred node, GT node).

Units: metres, except inside GEO / TOPO, which work on CGNet's decimetre keys int(10 x), int(10 y).

Layout: `config` (PointLevelConfig, PRESETS, resolve_config), `graphs` (point graphs from lanes,
G-IoU, SDA), `matching` (interpolation, candidate pairs, greedy matching, sub-graph matching),
`apls_metric` (APLS); imports run one way, config <- graphs <- matching <- apls_metric <- this
package. TOPO's sub-graph propagation and `geo_topo` stay here, in the package namespace, where
`propagate_all` looks `_dfs_lockstep` up (tests patch it as an attribute of this package). Every name
of the former single module `point_level.py` is still an attribute of this package.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import numpy as np

from topogpt.data.lane_graph import LaneGraph
from topogpt.metrics.functional.point_level.apls_metric import _path_score as _path_score
from topogpt.metrics.functional.point_level.apls_metric import _shortest as _shortest
from topogpt.metrics.functional.point_level.apls_metric import _snap as _snap
from topogpt.metrics.functional.point_level.apls_metric import _undirected as _undirected
from topogpt.metrics.functional.point_level.apls_metric import apls
from topogpt.metrics.functional.point_level.config import PRESETS, PointLevelConfig, resolve_config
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
from topogpt.metrics.functional.point_level.graphs import _row_key as _row_key
from topogpt.metrics.functional.point_level.matching import _DENSE_TABLE as _DENSE_TABLE
from topogpt.metrics.functional.point_level.matching import (
    _candidate_pairs,
    _InterpGraph,
    _subgraph_match,
    greedy_one_to_one,
    interpolate_graph,
    rtree_order,
)
from topogpt.metrics.functional.point_level.matching import _grid_pairs as _grid_pairs
from topogpt.metrics.functional.point_level.matching import _neighbour_pairs as _neighbour_pairs
from topogpt.metrics.functional.point_level.matching import _sorted_pairs as _sorted_pairs

__all__ = [
    "POINT_METRICS",
    "PRESETS",
    "PointGraph",
    "PointLevelConfig",
    "apls",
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


def propagate_all(
    adj: _InterpGraph, starts: np.ndarray, max_depth: float, chunk: int = 1 << 24
) -> tuple[np.ndarray, np.ndarray]:
    """`propagate` from every start at once: (sub-graph id, node) pairs, each sub-graph's set once.

    A vectorised walk expands all starts together, one edge per round, never stepping back to the
    node it came from (the DFS has already visited it), into a self-loop or into the start. Where
    the walk reaches no node of a start twice, the reached nodes form a tree around the start;
    the DFS then pushes every node exactly once, from its tree parent, with the same summed depth
    (the same additions in the same order), so it visits exactly the walk's nodes. Starts whose walk
    reaches a node twice (merges, cycles within `max_depth`) run the exact DFS instead, all of them
    together (`_dfs_lockstep`).

    Args:
        adj: the neighbour lists (CSR, list order).
        starts: (S,) node ids.
        max_depth: sub-graph depth (same units as `adj.steps`).
        chunk: at most this many (start, node) cells of the duplicate table at a time.

    Returns:
        (sub (Q,), node (Q,)) int64, grouped by sub-graph id 0..S-1.
    """
    indptr, indices, steps = adj.indptr, adj.indices, adj.steps
    n = len(indptr) - 1
    starts = np.asarray(starts, np.int64)
    s_all = len(starts)
    if s_all == 0:
        z = np.zeros(0, np.int64)
        return z, z
    per = max(1, chunk // max(n, 1))
    subs, nodes = [], []
    slow: list[int] = []
    for lo in range(0, s_all, per):
        st = starts[lo : lo + per]
        s = len(st)
        seen = np.zeros(s * n, bool)
        bad = np.zeros(s, bool)
        w = np.arange(s, dtype=np.int64)
        v, par, d = st.copy(), np.full(s, -1, np.int64), np.zeros(s)
        seen[w * n + v] = True
        out_w, out_v = [w], [v]
        while len(w):
            go = (d < max_depth) & ~bad[w]
            w, v, par, d = w[go], v[go], par[go], d[go]
            cnt = indptr[v + 1] - indptr[v]
            total = int(cnt.sum())
            if total == 0:
                break
            rep = np.repeat(np.arange(len(v)), cnt)
            k = np.arange(total) - np.repeat(np.cumsum(cnt) - cnt - indptr[v], cnt)
            nv = indices[k]
            nw = w[rep]
            keep = (nv != par[rep]) & (nv != v[rep]) & (nv != st[nw])
            rep, k, nv, nw = rep[keep], k[keep], nv[keep], nw[keep]
            key = nw * n + nv
            dup = seen[key]
            srt = np.sort(key)
            twice = srt[1:][srt[1:] == srt[:-1]]
            bad[nw[dup]] = True
            bad[twice // n] = True
            seen[key] = True
            par, v, w, d = v[rep], nv, nw, d[rep] + steps[k]
            out_w.append(w)
            out_v.append(v)
        ow, ov = np.concatenate(out_w), np.concatenate(out_v)
        good = ~bad[ow]
        subs.append(ow[good] + lo)
        nodes.append(ov[good])
        slow.extend((np.flatnonzero(bad) + lo).tolist())
    if slow:
        slow_ids = np.asarray(slow, np.int64)
        per = max(1, chunk // max(n, 1))
        for lo in range(0, len(slow_ids), per):
            ids = slow_ids[lo : lo + per]
            sub, node = _dfs_lockstep(adj, starts[ids], max_depth)
            subs.append(ids[sub])
            nodes.append(node)
    sub, node = np.concatenate(subs), np.concatenate(nodes)
    order = np.argsort(sub, kind="stable")
    return sub[order], node[order]


def _dfs_lockstep(adj: _InterpGraph, starts: np.ndarray, max_depth: float) -> tuple[np.ndarray, np.ndarray]:
    """`propagate` (the exact DFS) for many starts at once, one pop per start and round.

    Every start keeps its own LIFO stack (a row of a 2-D array) and visited set (a row of a flat
    table); a round pops the top of every non-empty stack, marks it visited and, below
    `max_depth`, pushes its unvisited neighbours in list order, so each start sees exactly the
    sequence of pops of the sequential DFS.

    Returns:
        (sub (Q,), node (Q,)) int64, every start's visited set, grouped by start index.
    """
    indptr, indices, steps = adj.indptr, adj.indices, adj.steps
    n = len(indptr) - 1
    s = len(starts)
    cap = 64
    stack_v = np.zeros((s, cap), np.int64)
    stack_d = np.zeros((s, cap))
    stack_v[:, 0] = starts
    top = np.ones(s, np.int64)
    visited = np.zeros(s * n, bool)
    active = np.arange(s)
    while len(active):
        top[active] -= 1
        t = top[active]
        cur, dep = stack_v[active, t], stack_d[active, t]
        visited[active * n + cur] = True
        go = dep < max_depth
        a2, cur, dep = active[go], cur[go], dep[go]
        cnt = indptr[cur + 1] - indptr[cur]
        if cnt.sum():
            first = np.cumsum(cnt) - cnt
            rep = np.repeat(np.arange(len(a2)), cnt)
            k = np.arange(len(rep)) - np.repeat(first - indptr[cur], cnt)
            nv, owner = indices[k], a2[rep]
            push = ~visited[owner * n + nv]
            rep, k, nv, owner = rep[push], k[push], nv[push], owner[push]
            counts = np.bincount(rep, minlength=len(a2))
            pos = top[owner] + np.arange(len(rep)) - (np.cumsum(counts) - counts)[rep]
            if len(pos) and pos.max() >= cap:
                grow = max(cap, int(pos.max()) + 1 - cap)
                stack_v = np.pad(stack_v, ((0, 0), (0, grow)))
                stack_d = np.pad(stack_d, ((0, 0), (0, grow)))
                cap += grow
            stack_v[owner, pos] = nv
            stack_d[owner, pos] = dep[rep] + steps[k]
            top[a2] += counts
        active = active[top[active] > 0]
    sub, node = np.divmod(np.flatnonzero(visited), n)
    return sub, node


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
    out_deg = np.diff(gi_.indptr)
    topo_sel = np.arange(0, matched, cfg.topo_every)
    junction_sel = np.flatnonzero(out_deg[mg] > 1)
    sel = np.union1d(topo_sel, junction_sel)
    depth = cfg.prop_dist * 10.0
    is_topo = np.isin(sel, topo_sel)
    is_junction = np.isin(sel, junction_sel)

    def scaled_f1(mask: np.ndarray, empty: float) -> float:
        if not mask.any():
            return empty
        return _f1(geo_p * float(p_sub[mask].mean()), geo_r * float(r_sub[mask].mean()))

    topo_empty = nan if cfg.topo_nan_without_match else 0.0
    if cfg.cgnet_graphs:
        p_sub, r_sub = _cgnet_subgraph_match(pi_, gi_, mp[sel], mg[sel], depth, radius)
        return _f1(geo_p, geo_r), scaled_f1(is_topo, topo_empty), scaled_f1(is_junction, nan)
    # one walk over the disjoint union of both graphs (GT nodes offset by n_p)
    both = _InterpGraph(
        np.zeros((0, 2)),
        np.concatenate([pi_.indptr, gi_.indptr[1:] + pi_.indptr[-1]]),
        np.concatenate([pi_.indices, gi_.indices + n_p]),
        np.concatenate([pi_.steps, gi_.steps]),
    )
    sub, node = propagate_all(both, np.concatenate([mp[sel], mg[sel] + n_p]), depth)
    is_p = sub < len(sel)
    pred_sub = (sub[is_p], node[is_p])
    gt_sub = (sub[~is_p] - len(sel), node[~is_p] - n_p)
    p_sub, r_sub = _subgraph_match(len(sel), pred_sub, gt_sub, (pp, gg))
    return _f1(geo_p, geo_r), scaled_f1(is_topo, topo_empty), scaled_f1(is_junction, nan)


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
