"""Compiled (numba) loops of the point-level metrics, each the sequential definition it replaces.

- `shortest_paths`: single-source shortest paths from every source on an undirected CSR graph
  (label correcting, Dijkstra where that would take long). Every distance is the smallest
  left-to-right sum of edge lengths along a path: the same float the scipy / networkx Dijkstra
  computes, whatever order nodes are reached in.
- `path_costs`: APLS's node pairs (row-major, as `np.nonzero` lists them) and their costs, one
  source at a time, without (N, N) matrices.
- `dfs_subgraphs`: CGNet's `propagateByDistance` (LIFO stack, neighbours pushed in list order,
  visited when popped, depth summed along the DFS path) from many starts.
- `greedy_match`: the sequential greedy one-to-one matching of pairs given in priority order.
- `subgraph_match_counts`: that matching for every (pred sub-graph, GT sub-graph) couple, over the
  frame's candidate pairs restricted to the couple, in their global priority order.
- `nearest_edges` / `close_pairs`: APLS's snapping candidates and GEO's node pairs from a grid of
  cells (a table of cell starts, or sorted cell keys for a sparse grid), exact distances for the
  candidates.
- `interpolate_pairs`: CGNet's edge interpolation into neighbour lists.
- `first_occurrence`: equal rows grouped in first-occurrence order (hash table).

Compiled on first use and cached beside this file (`cache=True`); no Python loop over points or
pairs remains in the hot path.
"""

from __future__ import annotations

import numpy as np
from numba import njit


def check_extent(what: str, cell: float, *arrays: np.ndarray) -> None:
    """A clear error where coordinates are not finite or span more grid cells than int64 keys hold."""
    pts = np.concatenate([np.asarray(x, np.float64).reshape(-1, 2) for x in arrays])
    if not len(pts):
        return
    if not np.isfinite(pts).all():
        raise ValueError(f"point-level metrics: {what} have non-finite coordinates")
    cells = (pts.max(axis=0) - pts.min(axis=0)) / cell + 3.0
    if float(cells[0]) * float(cells[1]) > 2.0**60:
        raise ValueError(
            f"point-level metrics: {what} span {pts.min(axis=0).tolist()} to {pts.max(axis=0).tolist()}, "
            f"too far for a grid of cells of {cell:g}: are the coordinates in metres?"
        )


@njit(cache=True, nogil=True)
def _sssp(indptr, indices, weights, src, limit, dist, queue, queued, touched):  # pragma: no cover - compiled
    """Shortest path lengths from `src` into `dist` (all inf on entry; inf beyond `limit`).

    Label correcting with a FIFO queue of the nodes to expand (each at most once in it): on the
    tree-like lane graphs every node is reached once, in linear time (about 1.2 expansions a node on
    the benchmark's graphs, against 1.6 for a stack). Its result is the Dijkstra result to the
    bit: both end at the least fixed point of d[v] = min(d[u] + w), which float addition, being
    monotone, makes the smallest left-to-right sum along any path. A search whose work passes 8 n
    (many cycles) is redone by Dijkstra.

    Returns:
        the number of nodes reached, listed in `touched` (-1: after Dijkstra, reset `dist` whole).
    """
    n = len(indptr) - 1
    dist[src] = 0.0
    queue[0], queued[src], touched[0] = src, True, src
    head, size, work, reached = 0, 1, 0, 1
    while size and work <= 8 * n:
        u = queue[head]
        head = head + 1 if head + 1 < n else 0
        size -= 1
        queued[u] = False
        du = dist[u]
        lo, hi = indptr[u], indptr[u + 1]
        work += hi - lo
        for k in range(lo, hi):
            v = indices[k]
            nd = du + weights[k]
            if nd < dist[v] and nd <= limit:
                if dist[v] == np.inf:
                    touched[reached] = v
                    reached += 1
                dist[v] = nd
                if not queued[v]:
                    tail = head + size
                    queue[tail if tail < n else tail - n] = v
                    queued[v] = True
                    size += 1
    if size == 0:
        return reached
    while size:  # gave up: clear the queue and run Dijkstra
        queued[queue[head]] = False
        head = head + 1 if head + 1 < n else 0
        size -= 1
    dist[:] = np.inf
    _dijkstra(indptr, indices, weights, src, limit, dist)
    return -1


@njit(cache=True, nogil=True)
def shortest_paths(indptr, indices, weights, sources, limit):  # pragma: no cover - compiled
    """(S, n) shortest path lengths from `sources` (inf where unreachable or longer than `limit`)."""
    n = len(indptr) - 1
    out = np.full((len(sources), n), np.inf)
    queue, queued, touched = np.empty(n, np.int64), np.zeros(n, np.bool_), np.empty(n, np.int64)
    for row in range(len(sources)):
        _sssp(indptr, indices, weights, sources[row], limit, out[row], queue, queued, touched)
    return out


@njit(cache=True, nogil=True)
def _dijkstra(indptr, indices, weights, src, limit, dist):  # pragma: no cover - compiled
    """Dijkstra from one source into `dist` (all inf on entry); binary heap with lazy deletion."""
    n = len(indptr) - 1
    cap = len(indices) + 1
    heap_d = np.empty(cap)
    heap_v = np.empty(cap, np.int64)
    done = np.zeros(n, np.bool_)
    dist[src] = 0.0
    heap_d[0], heap_v[0] = 0.0, src
    size = 1
    while size:
        du, u = heap_d[0], heap_v[0]
        size -= 1
        last_d, last_v = heap_d[size], heap_v[size]
        i = 0
        while True:  # sift the last entry down from the root
            c = 2 * i + 1
            if c >= size:
                break
            if c + 1 < size and heap_d[c + 1] < heap_d[c]:
                c += 1
            if heap_d[c] < last_d:
                heap_d[i], heap_v[i] = heap_d[c], heap_v[c]
                i = c
            else:
                break
        heap_d[i], heap_v[i] = last_d, last_v
        if done[u]:
            continue
        done[u] = True
        for k in range(indptr[u], indptr[u + 1]):
            v = indices[k]
            nd = du + weights[k]
            if not done[v] and nd < dist[v] and nd <= limit:
                dist[v] = nd
                if size == cap:  # a node pushed again for every improvement: grow
                    cap *= 2
                    grown_d, grown_v = np.empty(cap), np.empty(cap, np.int64)
                    grown_d[:size], grown_v[:size] = heap_d[:size], heap_v[:size]
                    heap_d, heap_v = grown_d, grown_v
                i = size
                size += 1
                while i > 0:  # sift up
                    p = (i - 1) // 2
                    if heap_d[p] > nd:
                        heap_d[i], heap_v[i] = heap_d[p], heap_v[p]
                        i = p
                    else:
                        break
                heap_d[i], heap_v[i] = nd, v


@njit(cache=True, nogil=True)
def path_costs(src_graph, dst_graph, where, min_length, unsnapped_all):  # pragma: no cover - compiled
    """APLS's one-way costs: for every pair (s, t), s != t, connected in the source graph with L >= min_length
    (or any L where s did not snap, `unsnapped_all`), in row-major order: min(1, |L - L'| / L), L' the path
    length between their snapped nodes in the other graph (1 where either did not snap or L' is inf).

    One source at a time: its shortest paths in the source graph, then (limited to twice its longest
    selected L: a longer L' costs 1 either way) from its snapped node in the other graph.
    """
    ip_s, ix_s, w_s = src_graph
    ip_d, ix_d, w_d = dst_graph
    n, n2 = len(ip_s) - 1, len(ip_d) - 1
    d_s, d_d = np.full(n, np.inf), np.full(n2, np.inf)
    queue, queued, touched = np.empty(n, np.int64), np.zeros(n, np.bool_), np.empty(n, np.int64)
    queue2, queued2, touched2 = np.empty(n2, np.int64), np.zeros(n2, np.bool_), np.empty(n2, np.int64)
    # connected components of the source graph, each one's nodes ascending: a source reaches exactly its own
    label = np.full(n, -1, np.int64)
    n_comp = 0
    for r in range(n):
        if label[r] >= 0:
            continue
        label[r], queue[0], size = n_comp, r, 1
        while size:
            size -= 1
            u = queue[size]
            for k in range(ip_s[u], ip_s[u + 1]):
                if label[ix_s[k]] < 0:
                    label[ix_s[k]] = n_comp
                    queue[size] = ix_s[k]
                    size += 1
        n_comp += 1
    comp_ptr = np.zeros(n_comp + 1, np.int64)
    for t in range(n):
        comp_ptr[label[t] + 1] += 1
    for c in range(n_comp):
        comp_ptr[c + 1] += comp_ptr[c]
    fill = comp_ptr[:-1].copy()
    comp_nodes = np.empty(n, np.int64)
    for t in range(n):
        comp_nodes[fill[label[t]]] = t
        fill[label[t]] += 1
    cost = np.empty(max(16, n), np.float64)
    q = 0
    for s in range(n):
        lo, hi = comp_ptr[label[s]], comp_ptr[label[s] + 1]
        if hi - lo < 2:
            continue
        reached = _sssp(ip_s, ix_s, w_s, s, np.inf, d_s, queue, queued, touched)
        ws = where[s]
        free = unsnapped_all and ws < 0
        longest, any_pair = 0.0, False
        for j in range(lo, hi):
            t = comp_nodes[j]
            d = d_s[t]
            if t != s and (d >= min_length or free):
                any_pair = True
                longest = max(longest, d)
        if any_pair:
            reached2 = 0
            if ws >= 0:
                reached2 = _sssp(ip_d, ix_d, w_d, ws, 2.0 * longest, d_d, queue2, queued2, touched2)
            if q + hi - lo > len(cost):
                grown = np.empty(2 * (q + hi - lo))
                grown[:q] = cost[:q]
                cost = grown
            for j in range(lo, hi):
                t = comp_nodes[j]
                d = d_s[t]
                if t == s or not (d >= min_length or free):
                    continue
                wt = where[t]
                if ws >= 0 and wt >= 0:
                    c = abs(d - d_d[wt]) / d
                    cost[q] = c if c < 1.0 or c != c else 1.0
                else:
                    cost[q] = 1.0
                q += 1
            if ws >= 0:
                if reached2 < 0:
                    d_d[:] = np.inf
                else:
                    for k in range(reached2):
                        d_d[touched2[k]] = np.inf
        if reached < 0:
            d_s[:] = np.inf
        else:
            for k in range(reached):
                d_s[touched[k]] = np.inf
    return cost[:q].copy()


@njit(cache=True, nogil=True)
def dfs_subgraphs(indptr, indices, steps, starts, max_depth):  # pragma: no cover - compiled
    """`propagate` from every start: (ptr (S + 1,), nodes) with start i's visited set in nodes[ptr[i]:ptr[i+1]]."""
    n = len(indptr) - 1
    seen = np.full(n, -1, np.int64)  # start row that visited the node
    stack_v = np.empty(64, np.int64)
    stack_d = np.empty(64)
    nodes = np.empty(max(64, 4 * len(starts)), np.int64)
    ptr = np.zeros(len(starts) + 1, np.int64)
    q = 0
    for row in range(len(starts)):
        stack_v[0], stack_d[0] = starts[row], 0.0
        top = 1
        while top:
            top -= 1
            cur, depth = stack_v[top], stack_d[top]
            if seen[cur] != row:
                seen[cur] = row
                if q == len(nodes):
                    grown = np.empty(2 * len(nodes), np.int64)
                    grown[:q] = nodes[:q]
                    nodes = grown
                nodes[q] = cur
                q += 1
            if depth >= max_depth:
                continue
            for k in range(indptr[cur], indptr[cur + 1]):
                nei = indices[k]
                if seen[nei] == row:
                    continue
                if top == len(stack_v):
                    grown_v, grown_d = np.empty(2 * top, np.int64), np.empty(2 * top)
                    grown_v[:top], grown_d[:top] = stack_v[:top], stack_d[:top]
                    stack_v, stack_d = grown_v, grown_d
                stack_v[top], stack_d[top] = nei, depth + steps[k]
                top += 1
        ptr[row + 1] = q
    return ptr, nodes[:q].copy()


@njit(cache=True, nogil=True)
def greedy_match(a, b, n_a, n_b):  # pragma: no cover - compiled
    """Accept pair k (in order) iff neither a[k] nor b[k] was taken by an earlier accepted pair."""
    used_a = np.zeros(n_a, np.bool_)
    used_b = np.zeros(n_b, np.bool_)
    accepted = np.zeros(len(a), np.bool_)
    for k in range(len(a)):
        if not used_a[a[k]] and not used_b[b[k]]:
            accepted[k] = used_a[a[k]] = used_b[b[k]] = True
    return accepted


@njit(cache=True, nogil=True)
def subgraph_match_counts(ptr_p, nodes_p, ptr_g, nodes_g, pp, gg, n_pred):  # pragma: no cover - compiled
    """Matched pairs of every couple i: the greedy over the frame's pairs (pred in sub-graph i, GT in
    sub-graph i) in global priority order, for all couples in one pass over the pairs.

    Each pair (p, g), in order, is offered to every couple whose pred sub-graph holds p (an inverted
    index) and accepted there when g is in its GT sub-graph and neither is taken yet: the sequential
    greedy of every couple at once, without sorting any couple's pairs.
    """
    n_s = len(ptr_p) - 1
    # pred node -> (couple, entry) of its sub-graph memberships
    inv_ptr = np.zeros(n_pred + 1, np.int64)
    for j in range(len(nodes_p)):
        inv_ptr[nodes_p[j] + 1] += 1
    for v in range(n_pred):
        inv_ptr[v + 1] += inv_ptr[v]
    fill = inv_ptr[:-1].copy()
    inv_sub = np.empty(len(nodes_p), np.int64)
    for i in range(n_s):
        for j in range(ptr_p[i], ptr_p[i + 1]):
            inv_sub[fill[nodes_p[j]]] = i
            fill[nodes_p[j]] += 1
    used_p = np.zeros(len(nodes_p), np.bool_)
    # (couple, GT node) memberships in an open-addressing table: state 1 member, 2 taken
    n_gt = 1
    for j in range(len(nodes_g)):
        n_gt = max(n_gt, nodes_g[j] + 1)
    for q in range(len(gg)):
        n_gt = max(n_gt, gg[q] + 1)
    size = 1
    while size < 2 * len(nodes_g) + 2:
        size *= 2
    keys = np.full(size, -1, np.int64)
    state = np.zeros(size, np.int8)
    for i in range(n_s):
        for j in range(ptr_g[i], ptr_g[i + 1]):
            key = i * n_gt + nodes_g[j]
            h = ((key * np.int64(-7046029254386353131)) >> np.int64(17)) & (size - 1)
            while keys[h] >= 0 and keys[h] != key:
                h = (h + 1) & (size - 1)
            keys[h], state[h] = key, 1
    matched = np.zeros(n_s, np.int64)
    for q in range(len(pp)):
        p, g = pp[q], gg[q]
        for e in range(inv_ptr[p], inv_ptr[p + 1]):
            if used_p[e]:
                continue
            key = inv_sub[e] * n_gt + g
            h = ((key * np.int64(-7046029254386353131)) >> np.int64(17)) & (size - 1)
            while keys[h] >= 0 and keys[h] != key:
                h = (h + 1) & (size - 1)
            if keys[h] == key and state[h] == 1:
                state[h] = 2
                used_p[e] = True
                matched[inv_sub[e]] += 1
    return matched


@njit(cache=True, nogil=True)
def nearest_edges(points, nodes, edges, snap):  # pragma: no cover - compiled
    """Every point's nearest edge among those within `snap` (lowest edge index on ties).

    Edges are cut into pieces of at most 2 `snap`, bucketed by the cell of their midpoints (cells of
    `radius` = half a piece + `snap`); a point looks at the pieces of its 3 x 3 cells, which include
    every edge within `snap` of it.

    Returns:
        (edge (P,) int64, t (P,) in [0, 1], projection (P, 2), distance (P,) inf where no edge is
        within reach); edge 0, t 0 and projection (0, 0) where none is.
    """
    n_e, n_q = len(edges), len(points)
    best = np.zeros(n_q, np.int64)
    t_b = np.zeros(n_q)
    proj_b = np.zeros((n_q, 2))
    d_b = np.full(n_q, np.inf)
    ax, ay = np.empty(n_e), np.empty(n_e)
    abx, aby, den = np.empty(n_e), np.empty(n_e), np.empty(n_e)
    pieces = np.empty(n_e, np.int64)
    h = 2.0 * snap
    half = 0.0
    for e in range(n_e):
        ax[e], ay[e] = nodes[edges[e, 0], 0], nodes[edges[e, 0], 1]
        abx[e], aby[e] = nodes[edges[e, 1], 0] - ax[e], nodes[edges[e, 1], 1] - ay[e]
        den[e] = abx[e] ** 2 + aby[e] ** 2
        length = np.sqrt(den[e])
        pieces[e] = max(1, int(np.ceil(length / h)))
        half = max(half, length / pieces[e] / 2.0)
    cell = (half + snap) * (1.0 + 1e-9) + 1e-9
    n_p = int(pieces.sum())
    mx, my = np.empty(n_p), np.empty(n_p)
    piece_edge = np.empty(n_p, np.int64)
    j = 0
    for e in range(n_e):
        for k in range(pieces[e]):
            f = (k + 0.5) / pieces[e]
            mx[j], my[j] = ax[e] + f * abx[e], ay[e] + f * aby[e]
            piece_edge[j] = e
            j += 1
    x0, y0, nx, ny, starts, keys, order = _grid(mx, my, cell)
    for q in range(n_q):
        px, py = points[q, 0], points[q, 1]
        qx = int(np.floor(px / cell)) - x0 if np.isfinite(px) else -2
        qy = int(np.floor(py / cell)) - y0 if np.isfinite(py) else -2
        if qx < 0 or qy < 0 or qx >= nx or qy >= ny:
            continue
        for dx in range(-1, 2):
            for dy in range(-1, 2):
                if qx + dx < 0 or qx + dx >= nx or qy + dy < 0 or qy + dy >= ny:
                    continue
                k0 = (qx + dx) * ny + qy + dy
                lo, hi = _cell_range(starts, keys, k0)
                for i in range(lo, hi):
                    e = piece_edge[order[i]]
                    apx, apy = px - ax[e], py - ay[e]
                    t = (apx * abx[e] + apy * aby[e]) / den[e] if den[e] > 0 else 0.0
                    t = min(max(t, 0.0), 1.0)
                    prx, pry = ax[e] + t * abx[e], ay[e] + t * aby[e]
                    d = np.sqrt((px - prx) ** 2 + (py - pry) ** 2)
                    if d < d_b[q] or (d == d_b[q] and e < best[q]):
                        best[q], t_b[q], d_b[q] = e, t, d
                        proj_b[q, 0], proj_b[q, 1] = prx, pry
    for q in range(n_q):  # candidates only within snap, as the callers use them
        if not d_b[q] <= snap:
            best[q], t_b[q], d_b[q] = 0, 0.0, np.inf
            proj_b[q, 0], proj_b[q, 1] = 0.0, 0.0
    return best, t_b, proj_b, d_b


@njit(cache=True, nogil=True)
def first_occurrence(k1, k2, never_equal):  # pragma: no cover - compiled
    """Rows (k1[i], k2[i]) grouped in first-occurrence order by an open-addressing hash table.

    Args:
        k1, k2: (N,) int64 halves of every row's key (equal rows, equal keys).
        never_equal: (N,) bool, rows equal to no other (NaN coordinates).

    Returns:
        (first (G,) ascending index of every group's first row, group (N,) in 0..G-1).
    """
    n = len(k1)
    size = 1
    while size < 2 * n:
        size *= 2
    slot_row = np.full(size, -1, np.int64)
    group = np.empty(n, np.int64)
    first = np.empty(n, np.int64)
    n_groups = 0
    for i in range(n):
        if never_equal[i]:
            group[i] = n_groups
            first[n_groups] = i
            n_groups += 1
            continue
        h = (k1[i] * np.int64(-7046029254386353131)) ^ (k2[i] * np.int64(-4658895280553007687))
        h ^= h >> np.int64(29)
        s = h & (size - 1)
        while True:
            r = slot_row[s]
            if r < 0:
                slot_row[s] = i
                group[i] = n_groups
                first[n_groups] = i
                n_groups += 1
                break
            if k1[r] == k1[i] and k2[r] == k2[i]:
                group[i] = group[r]
                break
            s = (s + 1) & (size - 1)
    return first[:n_groups].copy(), group


#: Largest grid held as a dense table of cell starts (also at most 16 cells a point; else sorted keys
#: and binary search).
_DENSE_CELLS = 1 << 22


@njit(cache=True, nogil=True)
def _grid(xs, ys, cell):  # pragma: no cover - compiled
    """Points bucketed by cell: (x0, y0, nx, ny, starts, keys, order).

    The points of cell key k = (cx - x0) * ny + (cy - y0) are order[lo:hi] with (lo, hi) =
    `_cell_range`: from the table `starts` (nx * ny + 1) when the grid is small, else by binary
    search in the sorted `keys`.
    """
    if (xs.max() - xs.min()) / cell * ((ys.max() - ys.min()) / cell) > 2.0**60:
        raise ValueError("point-level metrics: coordinates too far apart for a grid of cells (are they metres?)")
    cx = np.floor(xs / cell).astype(np.int64)
    cy = np.floor(ys / cell).astype(np.int64)
    x0, y0 = cx.min() - 1, cy.min() - 1
    nx, ny = cx.max() - x0 + 2, cy.max() - y0 + 2
    key = (cx - x0) * ny + (cy - y0)
    order = np.argsort(key, kind="mergesort")
    keys = key[order]
    if nx * ny <= min(_DENSE_CELLS, 16 * len(xs) + 1024):
        starts = np.zeros(nx * ny + 1, np.int64)
        for k in keys:
            starts[k + 1] += 1
        for k in range(nx * ny):
            starts[k + 1] += starts[k]
    else:
        starts = np.zeros(0, np.int64)
    return x0, y0, nx, ny, starts, keys, order


@njit(cache=True, nogil=True)
def _cell_range(starts, keys, k0):  # pragma: no cover - compiled
    """(lo, hi): the sorted positions of cell k0's points."""
    if len(starts):
        return starts[k0], starts[k0 + 1]
    lo, hi = 0, len(keys)
    while lo < hi:
        mid = (lo + hi) // 2
        if keys[mid] < k0:
            lo = mid + 1
        else:
            hi = mid
    end = lo
    while end < len(keys) and keys[end] == k0:
        end += 1
    return lo, end


@njit(cache=True, nogil=True)
def close_pairs(a, b, radius, b_rank):  # pragma: no cover - compiled
    """(a, b) index pairs with squared distance < radius^2 and that distance, in (a, b_rank[b]) order.

    `b` bucketed in cells slightly larger than `radius`; each `a` point looks at its 3 x 3 cells.
    """
    cell = radius * (1.0 + 1e-9)
    r2 = radius * radius
    x0, y0, nx, ny, starts, keys, order = _grid(b[:, 0], b[:, 1], cell)
    cap = max(64, 4 * len(a))
    pa, pb, pr = np.empty(cap, np.int64), np.empty(cap, np.int64), np.empty(cap)
    q = 0
    for i in range(len(a)):
        qx = int(np.floor(a[i, 0] / cell)) - x0
        qy = int(np.floor(a[i, 1] / cell)) - y0
        if qx < 0 or qy < 0 or qx >= nx or qy >= ny:
            continue
        start = q
        for dx in range(-1, 2):
            for dy in range(-1, 2):
                if qx + dx < 0 or qx + dx >= nx or qy + dy < 0 or qy + dy >= ny:
                    continue
                k0 = (qx + dx) * ny + qy + dy
                lo, hi = _cell_range(starts, keys, k0)
                for m in range(lo, hi):
                    j = order[m]
                    r = (b[j, 0] - a[i, 0]) ** 2 + (b[j, 1] - a[i, 1]) ** 2
                    if r < r2:
                        if q == cap:
                            cap *= 2
                            ga, gb, gr = np.empty(cap, np.int64), np.empty(cap, np.int64), np.empty(cap)
                            ga[:q], gb[:q], gr[:q] = pa[:q], pb[:q], pr[:q]
                            pa, pb, pr = ga, gb, gr
                        pa[q], pb[q], pr[q] = i, j, r
                        q += 1
        for u in range(start + 1, q):  # this a point's pairs by b rank (insertion sort: a few)
            jb, jr, ku = pb[u], pr[u], b_rank[pb[u]]
            v = u - 1
            while v >= start and b_rank[pb[v]] > ku:
                pb[v + 1], pr[v + 1] = pb[v], pr[v]
                v -= 1
            pb[v + 1], pr[v + 1] = jb, jr
    return pa[:q].copy(), pb[:q].copy(), pr[:q].copy()


@njit(cache=True, nogil=True)
def interpolate_pairs(pairs, step, wx0, wx1, wy0, wy1, directed):  # pragma: no cover - compiled
    """CGNet `interpolateGraph` on its neighbour pairs (L, 4) (x1, y1, x2, y2), decimetres.

    Every pair cut into max(1, int(len / step)) pieces; a piece is kept when both its ends lie in
    the window [wx0, wx1) x [wy0, wy1); nodes in first-insertion order (nk1, nk2 per piece, -0.0 ==
    0.0 as in a dict), each neighbour added once, in insertion order (and back when undirected).

    Returns:
        (pos (N, 2), indptr (N + 1,), indices, steps) of the neighbour lists.
    """
    n_pieces = np.empty(len(pairs), np.int64)
    for p in range(len(pairs)):
        dx, dy = pairs[p, 0] - pairs[p, 2], pairs[p, 1] - pairs[p, 3]
        n_pieces[p] = max(2, int(np.sqrt(dx**2 + dy**2) / step) + 1) - 1
    total = int(n_pieces.sum())
    # nodes in first-insertion order through an open-addressing table on the coordinates (-0.0 == 0.0);
    # a piece's first end is the previous piece's second end whenever both were kept
    size = 1
    while size < 4 * total + 4:
        size *= 2
    slot = np.full(size, -1, np.int64)
    pos = np.empty((2 * total, 2))
    ids = np.empty(2 * total, np.int64)
    n_nodes, m = 0, 0
    for p in range(len(pairs)):
        x1, y1, x2, y2 = pairs[p, 0], pairs[p, 1], pairs[p, 2], pairs[p, 3]
        n_pts = n_pieces[p] + 1
        px, py = x1, y1
        prev_kept = False
        for i in range(1, n_pts):
            a = 1.0 - i / (n_pts - 1)
            x = x1 * a + x2 * (1 - a)
            y = y1 * a + y2 * (1 - a)
            kept = wx0 <= x < wx1 and wy0 <= y < wy1 and wx0 <= px < wx1 and wy0 <= py < wy1
            if kept:
                for end in range(2):
                    if end == 0 and prev_kept:
                        ids[2 * m] = ids[2 * m - 1]
                        continue
                    u, v = (px + 0.0, py + 0.0) if end == 0 else (x + 0.0, y + 0.0)
                    h = (np.int64(u * 1024.0) * np.int64(-7046029254386353131)) ^ (
                        np.int64(v * 1024.0) * np.int64(-4658895280553007687)
                    )
                    h = (h ^ (h >> np.int64(29))) & (size - 1)
                    while slot[h] >= 0 and not (pos[slot[h], 0] == u and pos[slot[h], 1] == v):
                        h = (h + 1) & (size - 1)
                    if slot[h] < 0:
                        slot[h] = n_nodes
                        pos[n_nodes, 0], pos[n_nodes, 1] = u, v
                        n_nodes += 1
                    ids[2 * m + end] = slot[h]
                m += 1
            prev_kept = kept
            px, py = x, y
    pos = pos[:n_nodes].copy()
    n_adj = m if directed else 2 * m
    src, dst = np.empty(n_adj, np.int64), np.empty(n_adj, np.int64)
    for k in range(m):
        n1, n2 = ids[2 * k], ids[2 * k + 1]
        if directed:
            src[k], dst[k] = n1, n2
        else:  # newgraph[nk1] gets nk2, then newgraph[nk2] gets nk1
            src[2 * k], dst[2 * k] = n1, n2
            src[2 * k + 1], dst[2 * k + 1] = n2, n1
    keep, _ = first_occurrence(src, dst, np.zeros(n_adj, np.bool_))
    n = len(pos)
    indptr = np.zeros(n + 1, np.int64)
    for k in keep:
        indptr[src[k] + 1] += 1
    for v in range(n):
        indptr[v + 1] += indptr[v]
    fill = indptr[:-1].copy()
    indices = np.empty(len(keep), np.int64)
    steps = np.empty(len(keep))
    for k in keep:  # stable by source: each list in insertion order
        u, v = src[k], dst[k]
        indices[fill[u]] = v
        steps[fill[u]] = np.sqrt((pos[u, 0] - pos[v, 0]) ** 2 + (pos[u, 1] - pos[v, 1]) ** 2)
        fill[u] += 1
    return pos, indptr, indices, steps


@njit(cache=True, nogil=True)
def csr_by_source(n, src, dst, w):  # pragma: no cover - compiled
    """(indptr, dst, w) grouped by source node, each group in input order (a stable counting sort)."""
    indptr = np.zeros(n + 1, np.int64)
    for u in src:
        indptr[u + 1] += 1
    for v in range(n):
        indptr[v + 1] += indptr[v]
    fill = indptr[:-1].copy()
    out_dst, out_w = np.empty(len(src), np.int64), np.empty(len(src))
    for k in range(len(src)):
        out_dst[fill[src[k]]], out_w[fill[src[k]]] = dst[k], w[k]
        fill[src[k]] += 1
    return indptr, out_dst, out_w


@njit(cache=True, nogil=True)
def break_ties_by_index(keys, order):  # pragma: no cover - compiled
    """Make `order` (an argsort of `keys`, any algorithm) stable in place: each run of equal keys by index."""
    i = 0
    n = len(order)
    while i < n:
        j = i + 1
        while j < n and keys[order[j]] == keys[order[i]]:
            j += 1
        if j - i > 1:
            order[i:j].sort()
        i = j
    return order


@njit(cache=True, nogil=True)
def nearest_nodes(points, nodes, radius):  # pragma: no cover - compiled
    """Every point's nearest node within `radius` (lowest index on ties): (node or -1, distance or inf)."""
    best = np.full(len(points), -1, np.int64)
    d_b = np.full(len(points), np.inf)
    if len(nodes) == 0:
        return best, d_b
    cell = radius * (1.0 + 1e-9) + 1e-12
    x0, y0, nx, ny, starts, keys, order = _grid(nodes[:, 0], nodes[:, 1], cell)
    for q in range(len(points)):
        px, py = points[q, 0], points[q, 1]
        if not (np.isfinite(px) and np.isfinite(py)):
            continue
        qx, qy = int(np.floor(px / cell)) - x0, int(np.floor(py / cell)) - y0
        if qx < 0 or qy < 0 or qx >= nx or qy >= ny:
            continue
        for dx in range(-1, 2):
            for dy in range(-1, 2):
                if qx + dx < 0 or qx + dx >= nx or qy + dy < 0 or qy + dy >= ny:
                    continue
                lo, hi = _cell_range(starts, keys, (qx + dx) * ny + qy + dy)
                for m in range(lo, hi):
                    j = order[m]
                    d = np.sqrt((px - nodes[j, 0]) ** 2 + (py - nodes[j, 1]) ** 2)
                    if d <= radius and (d < d_b[q] or (d == d_b[q] and j < best[q])):
                        best[q], d_b[q] = j, d
    return best, d_b
