"""Compiled (numba) graph searches and matchings of the point-level metrics, each the sequential
definition it replaces.

- `path_costs`: APLS's node pairs (row-major, as `np.nonzero` lists them) and their costs, one
  source at a time over its connected component, without (N, N) matrices; its searches (`_sssp`:
  label correcting, Dijkstra where that would take long) give every distance as the smallest
  left-to-right sum of edge lengths along a path, the float the scipy / networkx Dijkstra computes.
- `dfs_subgraphs`: CGNet's `propagateByDistance` (LIFO stack, neighbours pushed in list order,
  visited when popped, depth summed along the DFS path) from many starts.
- `greedy_match`: the sequential greedy one-to-one matching of pairs given in priority order.
- `subgraph_match_counts`: that matching for every (pred sub-graph, GT sub-graph) couple, over the
  frame's candidate pairs restricted to the couple, in their global priority order.
- `group_by` / `csr_by_source`: items grouped by a small integer key (a stable counting sort).

Compiled on first use and cached beside this file (`cache=True`). Geometry (cell grids, hashing,
interpolation): `grid_kernels`.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def _sssp(indptr, indices, weights, src, limit, dist, queue, queued, touched):  # pragma: no cover - compiled
    """Shortest path lengths from `src` into `dist` (all inf on entry; inf beyond `limit`).

    Label correcting with a FIFO queue of the nodes to expand (each at most once in it; `queue`
    holds at least n, and a longer one is moved back to its start less often): on the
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
    head, tail, work, reached = 0, 1, 0, 1  # the queue is queue[head:tail]: at most n nodes
    while head < tail and work <= 8 * n:
        u = queue[head]
        head += 1
        queued[u] = False
        du = dist[u]
        lo, hi = indptr[u], indptr[u + 1]
        work += hi - lo
        for k in range(lo, hi):
            v = indices[k]
            nd = du + weights[k]
            dv = dist[v]
            if nd < dv and nd <= limit:
                if dv == np.inf:
                    touched[reached] = v
                    reached += 1
                dist[v] = nd
                if not queued[v]:
                    if tail == len(queue):  # at the end of the buffer: move the queue to its start
                        queue[: tail - head] = queue[head:tail].copy()
                        head, tail = 0, tail - head
                    queue[tail] = v
                    tail += 1
                    queued[v] = True
    if head == tail:
        return reached
    for i in range(head, tail):  # gave up: clear the queue and run Dijkstra
        queued[queue[i]] = False
    dist[:] = np.inf
    _dijkstra(indptr, indices, weights, src, limit, dist)
    return -1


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
    queue, queued, touched = np.empty(4 * n + 16, np.int64), np.zeros(n, np.bool_), np.empty(n, np.int64)
    queue2, queued2, touched2 = np.empty(4 * n2 + 16, np.int64), np.zeros(n2, np.bool_), np.empty(n2, np.int64)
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
    comp_ptr, comp_nodes = group_by(n_comp, label)
    cost = np.empty(max(16, n), np.float64)
    q = 0
    for s in range(n):
        lo, hi = comp_ptr[label[s]], comp_ptr[label[s] + 1]
        if hi - lo < 2:
            continue
        reached = _sssp(ip_s, ix_s, w_s, s, np.inf, d_s, queue, queued, touched)
        ws = where[s]
        free = unsnapped_all and ws < 0
        # the longest selected L (none: no pair) is the component's longest L (d_s[s] = 0, and with L >= 0
        # some pair exists): a loop without branches
        longest = 0.0
        for j in range(lo, hi):
            longest = max(longest, d_s[comp_nodes[j]])
        if free or longest >= min_length:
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
                _reset(d_d, touched2, reached2)
        _reset(d_s, touched, reached)
    return cost[:q].copy()


@njit(cache=True, nogil=True, inline="always")
def _reset(dist, touched, reached):  # pragma: no cover - compiled
    """`dist` back to all inf after an `_sssp` that reached `reached` nodes (-1: all of them may be set)."""
    if reached < 0:
        dist[:] = np.inf
    else:
        for k in range(reached):
            dist[touched[k]] = np.inf


@njit(cache=True, nogil=True)
def dfs_subgraphs(indptr, indices, steps, starts, max_depth):  # pragma: no cover - compiled
    """`propagate` from every start: (ptr (S + 1,), nodes) with start i's visited set in nodes[ptr[i]:ptr[i+1]].

    The arrays grow here, between the searches, never inside `_dfs`' loop (numba's loops run several
    times slower where an array they use may be re-bound); a search that fills its stack is redone
    with twice the stack.
    """
    n = len(indptr) - 1
    seen = np.full(n, -1, np.int64)  # stamp of the search that visited the node
    stack_v = np.empty(64, np.int64)
    stack_d = np.empty(64)
    nodes = np.empty(max(64, 4 * len(starts)), np.int64)
    ptr = np.zeros(len(starts) + 1, np.int64)
    q, stamp = 0, 0
    for row in range(len(starts)):
        if q + n > len(nodes):  # a search adds at most n nodes
            grown = np.empty(max(2 * len(nodes), q + n), np.int64)
            grown[:q] = nodes[:q]
            nodes = grown
        end = _dfs(indptr, indices, steps, starts[row], max_depth, seen, stamp, stack_v, stack_d, nodes, q)
        while end < 0:  # the stack was full: again, with a new stamp and twice the stack
            stamp += 1
            stack_v, stack_d = np.empty(2 * len(stack_v), np.int64), np.empty(2 * len(stack_d))
            end = _dfs(indptr, indices, steps, starts[row], max_depth, seen, stamp, stack_v, stack_d, nodes, q)
        q = end
        stamp += 1
        ptr[row + 1] = q
    return ptr, nodes[:q].copy()


@njit(cache=True, nogil=True)
def _dfs(indptr, indices, steps, start, max_depth, seen, stamp, stack_v, stack_d, nodes, q):  # pragma: no cover
    """One `propagate`, its nodes marked `stamp` in `seen` and appended to nodes[q:] (room for all n):
    the new q, or -1 when the stack is full."""
    stack_v[0], stack_d[0] = start, 0.0
    top = 1
    while top:
        top -= 1
        cur, depth = stack_v[top], stack_d[top]
        if seen[cur] != stamp:
            seen[cur] = stamp
            nodes[q] = cur
            q += 1
        if depth >= max_depth:
            continue
        for k in range(indptr[cur], indptr[cur + 1]):
            nei = indices[k]
            if seen[nei] == stamp:
                continue
            if top == len(stack_v):
                return -1
            stack_v[top], stack_d[top] = nei, depth + steps[k]
            top += 1
    return q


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
def subgraph_match_counts(ptr_p, nodes_p, ptr_g, nodes_g, pp, gg, n_pred, n_gt):  # pragma: no cover - compiled
    """Matched pairs of every couple i: the greedy over the frame's pairs (pred in sub-graph i, GT in
    sub-graph i) in global priority order, for all couples in one pass over the pairs.

    Each pair (p, g), in order, is offered to every couple whose pred sub-graph holds p (an inverted
    index) and accepted there when g is in its GT sub-graph and neither is taken yet: the sequential
    greedy of every couple at once, without sorting any couple's pairs.
    """
    n_s = len(ptr_p) - 1
    couple_p = np.empty(len(nodes_p), np.int64)  # the couple of every pred sub-graph entry
    for i in range(n_s):
        couple_p[ptr_p[i] : ptr_p[i + 1]] = i
    inv_ptr, inv = group_by(n_pred, nodes_p)  # pred node -> its entries
    used_p = np.zeros(len(nodes_p), np.bool_)
    # (couple, GT node) memberships in an open-addressing table: state 1 member, 2 taken
    size = 1
    while size < 2 * len(nodes_g) + 2:
        size *= 2
    keys = np.full(size, -1, np.int64)
    state = np.zeros(size, np.int8)
    for i in range(n_s):
        for j in range(ptr_g[i], ptr_g[i + 1]):
            h = _slot(keys, i * n_gt + nodes_g[j])
            keys[h], state[h] = i * n_gt + nodes_g[j], 1
    matched = np.zeros(n_s, np.int64)
    for q in range(len(pp)):
        for x in range(inv_ptr[pp[q]], inv_ptr[pp[q] + 1]):  # indices, not a slice: no array made per pair
            e = inv[x]
            if used_p[e]:
                continue
            h = _slot(keys, couple_p[e] * n_gt + gg[q])
            if state[h] == 1:
                state[h] = 2
                used_p[e] = True
                matched[couple_p[e]] += 1
    return matched


@njit(cache=True, nogil=True, inline="always")
def _slot(keys, key):  # pragma: no cover - compiled
    """The slot of `key` in an open-addressing table of non-negative keys (-1 = empty; size a power of 2):
    where it is, else the empty slot where it would go."""
    mask = len(keys) - 1
    h = ((key * np.int64(-7046029254386353131)) >> np.int64(17)) & mask
    while keys[h] >= 0 and keys[h] != key:
        h = (h + 1) & mask
    return h


@njit(cache=True, nogil=True)
def group_by(n, keys):  # pragma: no cover - compiled
    """Items grouped by key in 0..n-1, each group in input order (a stable counting sort).

    Returns:
        (ptr (n + 1,), order): the items of key k are order[ptr[k]:ptr[k + 1]].
    """
    ptr = np.zeros(n + 1, np.int64)
    for k in keys:
        ptr[k + 1] += 1
    for v in range(n):
        ptr[v + 1] += ptr[v]
    fill = ptr[:-1].copy()
    order = np.empty(len(keys), np.int64)
    for i in range(len(keys)):
        order[fill[keys[i]]] = i
        fill[keys[i]] += 1
    return ptr, order


@njit(cache=True, nogil=True)
def csr_by_source(n, src, dst, w):  # pragma: no cover - compiled
    """(indptr, dst, w) grouped by source node, each group in input order."""
    indptr, order = group_by(n, src)
    return indptr, dst[order], w[order]
