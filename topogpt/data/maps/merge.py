"""Instance merging (the SLEDGE rule), once per map, before scenes are cut.

Every joint u -> v where u has exactly one successor and v exactly one predecessor is removed: the two
lanes become one. What remains splits only at forks (a lane with several successors) and merges (a
lane with several predecessors). A cycle made only of such joints (a closed ring road) becomes one
lane that starts and ends at the start of its member with the smallest id, with a self-loop edge and
`GlobalMap.rings` set. Exact duplicate polylines (same points to `dedup_tol` metres) are removed
first, their edges moved to the kept copy.

After merging, connected endpoints are made identical: all lane ends and starts that meet at one joint
(end of every predecessor, start of every successor, found as connected components) are snapped to
their mean, so a tokenizer quantizes them to one token and the 0.5 m rule recovers every edge.
"""

from __future__ import annotations

import logging

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from topogpt.data.maps.sources.base import GlobalMap
from topogpt.data.scene.lane_graph import LaneGraph

log = logging.getLogger(__name__)

#: A joint whose endpoints spread more than this (metres) is still snapped, but counted.
FAR_SNAP = 1.0


def _count(skips: dict[str, int], reason: str, n: int) -> None:
    if n:
        skips[reason] = skips.get(reason, 0) + int(n)


def _remap_edges(edges: np.ndarray, new_index: np.ndarray) -> np.ndarray:
    e = new_index[edges] if len(edges) else edges.reshape(0, 2)
    if len(e):
        e = e[(e >= 0).all(axis=1)]
        e = np.unique(e, axis=0)
    return e.astype(np.int64).reshape(-1, 2)


def remove_duplicates(g: GlobalMap, tol: float = 0.01) -> GlobalMap:
    """Drop lanes whose centerline equals an earlier lane's (same point count, points within `tol`)."""
    keys = [(len(p), np.round(p / tol).astype(np.int64).tobytes()) for p in g.lanes]
    first: dict[tuple[int, bytes], int] = {}
    rep = np.empty(g.num_lanes, dtype=np.int64)
    for i, k in enumerate(keys):
        rep[i] = first.setdefault(k, i)
    dup = rep != np.arange(g.num_lanes)
    if not dup.any():
        return g
    keep = np.flatnonzero(~dup)
    new_index = np.full(g.num_lanes, -1, np.int64)
    new_index[keep] = np.arange(len(keep))
    new_index = new_index[rep]  # a duplicate maps to its kept copy
    edges = _remap_edges(g.edges, new_index)
    skips = dict(g.skips)
    _count(skips, "duplicate_lanes", int(dup.sum()))
    return _subset(g, keep, edges, skips)


def _subset(g: GlobalMap, keep: np.ndarray, edges: np.ndarray, skips: dict[str, int]) -> GlobalMap:
    def pick(x):
        return None if x is None else [x[i] for i in keep]

    return GlobalMap(
        name=g.name,
        source=g.source,
        lanes=[g.lanes[i] for i in keep],
        ids=g.ids[keep],
        edges=edges,
        left=pick(g.left),
        right=pick(g.right),
        left_marks=pick(g.left_marks),
        right_marks=pick(g.right_marks),
        is_intersection=None if g.is_intersection is None else g.is_intersection[keep],
        rings=g.rings[keep],
        poses=g.poses,
        pose_logs=g.pose_logs,
        skips=skips,
    )


def _concat(parts: list[np.ndarray]) -> np.ndarray:
    """Join polylines end to start; the first point of every later part is dropped (it is the joint)."""
    if len(parts) == 1:
        return parts[0].copy()
    return np.concatenate([parts[0]] + [p[1:] for p in parts[1:]])


def _chains(g: GlobalMap) -> tuple[list[list[int]], list[bool]]:
    """Maximal non-branching chains of lane indices, and whether each is a closed ring."""
    n = g.num_lanes
    indeg, outdeg = g.in_degree(), g.out_degree()
    e = g.edges
    nxt = np.full(n, -1, np.int64)
    prv = np.full(n, -1, np.int64)
    if len(e):
        ok = (outdeg[e[:, 0]] == 1) & (indeg[e[:, 1]] == 1) & (e[:, 0] != e[:, 1])
        nxt[e[ok, 0]] = e[ok, 1]
        prv[e[ok, 1]] = e[ok, 0]
    seen = np.zeros(n, bool)
    chains, rings = [], []
    # Heads first, in id order, so the output order is deterministic.
    order = np.argsort(g.ids, kind="stable")
    for h in order[prv[order] < 0]:
        chain = [int(h)]
        seen[h] = True
        while nxt[chain[-1]] >= 0:
            chain.append(int(nxt[chain[-1]]))
            seen[chain[-1]] = True
        chains.append(chain)
        rings.append(False)
    # What is left lies on cycles of mergeable joints: cut each at its member with the smallest id.
    for s in order:
        if seen[s]:
            continue
        chain = [int(s)]
        seen[s] = True
        while not seen[nxt[chain[-1]]]:
            chain.append(int(nxt[chain[-1]]))
            seen[chain[-1]] = True
        chains.append(chain)
        rings.append(True)
    return chains, rings


def snap_endpoints(g: GlobalMap) -> GlobalMap:
    """Make the end of every predecessor and the start of every successor at one joint the same point."""
    n = g.num_lanes
    e = g.edges
    if n == 0 or len(e) == 0:
        return g
    # Node 2i = start of lane i, 2i + 1 = end of lane i; an edge (u, v) joins end(u) and start(v).
    a = coo_matrix((np.ones(len(e)), (2 * e[:, 0] + 1, 2 * e[:, 1])), shape=(2 * n, 2 * n))
    ncomp, comp = connected_components(a, directed=False)
    pts = np.stack([np.stack([p[0], p[-1]]) for p in g.lanes]).reshape(2 * n, 2)  # (2N, 2)
    size = np.bincount(comp, minlength=ncomp)
    mean = np.stack([np.bincount(comp, pts[:, d], ncomp) for d in (0, 1)], axis=1) / size[:, None]
    spread = np.zeros(ncomp)
    np.maximum.at(spread, comp, np.linalg.norm(pts - mean[comp], axis=1))
    skips = dict(g.skips)
    _count(skips, "far_snapped_joints", int(((spread > FAR_SNAP / 2) & (size > 1)).sum()))
    new = mean[comp].reshape(n, 2, 2)
    lanes = []
    for i, p in enumerate(g.lanes):
        q = p.copy()
        q[0], q[-1] = new[i, 0], new[i, 1]
        lanes.append(q)
    out = _subset(g, np.arange(n), e, skips)
    out.lanes = lanes
    return out


def merge_lanes(g: GlobalMap, dedup_tol: float = 0.01, snap: bool = True) -> GlobalMap:
    """Apply the SLEDGE merging rule to a whole map (see the module docstring).

    The merged lane keeps the id of its first member; boundaries are joined like centerlines; mark
    types are those of the first member; `is_intersection` is true when any member is.
    """
    g = remove_duplicates(g, dedup_tol)
    chains, rings = _chains(g)
    lane_of = np.empty(g.num_lanes, np.int64)
    for j, c in enumerate(chains):
        lane_of[c] = j
    first = np.array([c[0] for c in chains], np.int64)
    last = np.array([c[-1] for c in chains], np.int64)
    # Edges that survive leave a chain's last lane and enter a chain's first lane (rings: their closing joint).
    e = g.edges
    if len(e):
        is_last = np.zeros(g.num_lanes, bool)
        is_last[last] = True
        is_first = np.zeros(g.num_lanes, bool)
        is_first[first] = True
        keep = is_last[e[:, 0]] & is_first[e[:, 1]]
        new_edges = np.unique(lane_of[e[keep]], axis=0).reshape(-1, 2) if keep.any() else np.zeros((0, 2), np.int64)
    else:
        new_edges = np.zeros((0, 2), np.int64)

    def join(x):
        return None if x is None else [_concat([x[i] for i in c]) if len(x[c[0]]) else x[c[0]] for c in chains]

    skips = dict(g.skips)
    _count(skips, "merged_joints", g.num_lanes - len(chains))
    merged = GlobalMap(
        name=g.name,
        source=g.source,
        lanes=[_concat([g.lanes[i] for i in c]) for c in chains],
        ids=g.ids[first],
        edges=new_edges,
        left=join(g.left),
        right=join(g.right),
        left_marks=None if g.left_marks is None else [g.left_marks[c[0]] for c in chains],
        right_marks=None if g.right_marks is None else [g.right_marks[c[0]] for c in chains],
        is_intersection=None if g.is_intersection is None else np.array([g.is_intersection[c].any() for c in chains]),
        rings=np.array(rings, bool),
        poses=g.poses,
        pose_logs=g.pose_logs,
        skips=skips,
    )
    merged = remove_duplicates(merged, dedup_tol)
    return snap_endpoints(merged) if snap else merged


def non_branching_joints(g: GlobalMap) -> np.ndarray:
    """(J, 2) edges u -> v (u != v) with out_degree(u) == 1 and in_degree(v) == 1: none after merging."""
    e = g.edges
    if not len(e):
        return e.reshape(0, 2)
    indeg, outdeg = g.in_degree(), g.out_degree()
    bad = (outdeg[e[:, 0]] == 1) & (indeg[e[:, 1]] == 1) & (e[:, 0] != e[:, 1])
    return e[bad]


def endpoint_gaps(g: GlobalMap) -> np.ndarray:
    """(E,) distance between the end of each edge's predecessor and the start of its successor."""
    if not len(g.edges):
        return np.zeros(0)
    ends = np.stack([g.lanes[u][-1] for u in g.edges[:, 0]])
    starts = np.stack([g.lanes[v][0] for v in g.edges[:, 1]])
    return np.linalg.norm(ends - starts, axis=1)


def merge_graph(graph: LaneGraph) -> LaneGraph:
    """The SLEDGE rule on one scene's `LaneGraph`: join every non-branching joint, as `merge_lanes` does a map.

    A subset of a merged scene (the lanes a degraded raster still draws) has joints that no longer branch:
    where a removed branch left a fork, the two remaining lanes meet one to one. This is the graph that a reader
    of that raster alone would produce: lanes split only where the drawn lanes fork or merge. Lanes are
    resampled to the graph's point count; a merged ring keeps its closing edge as a self-loop, which `LaneGraph`
    drops and counts (`self_loop_edges`); duplicate lanes are kept once (`duplicate_lanes`).
    """
    if graph.num_lanes == 0 or len(graph.edges) == 0:
        return graph
    gm = GlobalMap(
        name=graph.name,
        source="scene",
        lanes=[p.astype(np.float64) for p in graph.lanes],
        ids=np.arange(graph.num_lanes, dtype=np.int64),
        edges=graph.edges.astype(np.int64),
    )
    merged = merge_lanes(gm, snap=False)
    out = LaneGraph.from_polylines(merged.lanes, merged.edges, k=graph.lanes.shape[1], name=graph.name)
    for reason in ("duplicate_lanes", "merged_joints"):
        _count(out.skips, reason, merged.skips.get(reason, 0))
    return out
