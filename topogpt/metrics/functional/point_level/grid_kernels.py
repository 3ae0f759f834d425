"""Compiled (numba) geometry of the point-level metrics: cell grids, hashing and interpolation.

- `nearest_edges` / `nearest_nodes` / `close_pairs`: APLS's snapping candidates and GEO's node
  pairs from a grid of cells (a table of cell starts, or sorted cell keys for a sparse grid), exact
  distances for the candidates; `break_ties_by_index` makes a quicksort of their distances stable.
- `first_occurrence`: equal rows grouped in first-occurrence order (hash table).
- `interpolate_pairs`: CGNet's edge interpolation into neighbour lists.

A grid refuses, with a `ValueError` that says why, coordinates that are not finite or too far
apart for int64 cell keys.

Compiled on first use and cached beside this file (`cache=True`). Searches and matchings:
`graph_kernels`.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from topogpt.metrics.functional.point_level.graph_kernels import group_by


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
        den[e] = abx[e] * abx[e] + aby[e] * aby[e]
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
    near = np.empty(9, np.int64)
    for q in range(n_q):
        px, py = points[q, 0], points[q, 1]
        be, bt, bd, bx, by = 0, 0.0, np.inf, 0.0, 0.0  # in locals, not in the arrays: faster
        for c in range(_near_cells(x0, y0, nx, ny, cell, px, py, near)):
            lo, hi = _cell_range(starts, keys, near[c])
            for i in range(lo, hi):
                e = piece_edge[order[i]]
                apx, apy = px - ax[e], py - ay[e]
                t = (apx * abx[e] + apy * aby[e]) / den[e] if den[e] > 0 else 0.0
                t = min(max(t, 0.0), 1.0)
                prx, pry = ax[e] + t * abx[e], ay[e] + t * aby[e]
                ux, uy = px - prx, py - pry
                d = np.sqrt(ux * ux + uy * uy)
                if d < bd or (d == bd and e < be):
                    be, bt, bd, bx, by = e, t, d, prx, pry
        best[q], t_b[q], d_b[q], proj_b[q, 0], proj_b[q, 1] = be, bt, bd, bx, by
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
    if not (np.isfinite(xs).all() and np.isfinite(ys).all()):
        raise ValueError("point-level metrics: non-finite coordinates (a graph node or a lane point)")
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


@njit(cache=True, nogil=True, inline="always")
def _near_cells(x0, y0, nx, ny, cell, px, py, out):  # pragma: no cover - compiled
    """The keys of the (up to 9) grid cells around (px, py) into `out`; returns how many (0 off the grid)."""
    if not (np.isfinite(px) and np.isfinite(py)):
        return 0
    qx, qy = int(np.floor(px / cell)) - x0, int(np.floor(py / cell)) - y0
    if qx < 0 or qy < 0 or qx >= nx or qy >= ny:
        return 0
    c = 0
    for dx in range(-1, 2):
        for dy in range(-1, 2):
            if 0 <= qx + dx < nx and 0 <= qy + dy < ny:
                out[c] = (qx + dx) * ny + qy + dy
                c += 1
    return c


@njit(cache=True, nogil=True)
def close_pairs(a, b, radius, b_rank):  # pragma: no cover - compiled
    """(a, b) index pairs with squared distance < radius^2 and that distance, in (a, b_rank[b]) order.

    `b` bucketed in cells slightly larger than `radius`; each `a` point looks at its 3 x 3 cells. The
    output arrays are sized once from the cells' counts: an array re-bound inside the loop (grown)
    makes numba's loop several times slower.
    """
    cell = radius * (1.0 + 1e-9)
    r2 = radius * radius
    x0, y0, nx, ny, starts, keys, order = _grid(b[:, 0], b[:, 1], cell)
    near = np.empty(9, np.int64)
    cap = 0
    for i in range(len(a)):  # an upper bound: every candidate of every a point
        for c in range(_near_cells(x0, y0, nx, ny, cell, a[i, 0], a[i, 1], near)):
            lo, hi = _cell_range(starts, keys, near[c])
            cap += hi - lo
    pb, pr = np.empty(cap, np.int64), np.empty(cap)
    ptr = np.zeros(len(a) + 1, np.int64)
    q = 0
    for i in range(len(a)):
        for c in range(_near_cells(x0, y0, nx, ny, cell, a[i, 0], a[i, 1], near)):
            lo, hi = _cell_range(starts, keys, near[c])
            for m in range(lo, hi):
                j = order[m]
                dx, dy = b[j, 0] - a[i, 0], b[j, 1] - a[i, 1]
                r = dx * dx + dy * dy
                if r < r2:
                    pb[q], pr[q] = j, r
                    q += 1
        ptr[i + 1] = q
    pa = np.empty(q, np.int64)
    for i in range(len(a)):  # each a point's pairs by b rank (insertion sort: a few)
        start = ptr[i]
        pa[start : ptr[i + 1]] = i
        for u in range(start + 1, ptr[i + 1]):
            jb, jr, ku = pb[u], pr[u], b_rank[pb[u]]
            v = u - 1
            while v >= start and b_rank[pb[v]] > ku:
                pb[v + 1], pr[v + 1] = pb[v], pr[v]
                v -= 1
            pb[v + 1], pr[v + 1] = jb, jr
    return pa, pb[:q].copy(), pr[:q].copy()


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
        n_pieces[p] = max(2, int(np.sqrt(dx * dx + dy * dy) / step) + 1) - 1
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
    indptr, order = group_by(len(pos), src[keep])  # stable by source: each list in insertion order
    heads, tails = src[keep][order], dst[keep][order]
    steps = np.sqrt((pos[heads, 0] - pos[tails, 0]) ** 2 + (pos[heads, 1] - pos[tails, 1]) ** 2)
    return pos, indptr, tails, steps


@njit(cache=True, nogil=True)
def break_ties_by_index(keys, order):  # pragma: no cover - compiled
    """Make `order` (an argsort of `keys`, any algorithm) stable in place: each run of equal keys by index."""
    i = 0
    n = len(order)
    while i < n:
        j = i + 1
        while j < n and keys[order[j]] == keys[order[i]]:
            j += 1
        if j - i > 32:
            order[i:j].sort()
            i = j
            continue
        for u in range(i + 1, j):  # a short run: insertion sort (most are 1 or 2 long)
            o = order[u]
            v = u - 1
            while v >= i and order[v] > o:
                order[v + 1] = order[v]
                v -= 1
            order[v + 1] = o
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
    # cells of at least `radius` (any size finds the same nodes: the ties are broken by index), about
    # 4 nodes a cell, so that the grid is a dense table
    area = (nodes[:, 0].max() - nodes[:, 0].min()) * (nodes[:, 1].max() - nodes[:, 1].min())
    if np.isfinite(area) and area / (4.0 * len(nodes)) > cell * cell:
        cell = np.sqrt(area / (4.0 * len(nodes)))
    x0, y0, nx, ny, starts, keys, order = _grid(nodes[:, 0], nodes[:, 1], cell)
    near = np.empty(9, np.int64)
    for q in range(len(points)):
        px, py = points[q, 0], points[q, 1]
        bj, bd = -1, np.inf  # in locals, not in the arrays: 3x faster
        for c in range(_near_cells(x0, y0, nx, ny, cell, px, py, near)):
            lo, hi = _cell_range(starts, keys, near[c])
            for m in range(lo, hi):
                j = order[m]
                dx, dy = px - nodes[j, 0], py - nodes[j, 1]
                d = np.sqrt(dx * dx + dy * dy)
                if d <= radius and (d < bd or (d == bd and j < bj)):
                    bj, bd = j, d
        best[q], d_b[q] = bj, bd
    return best, d_b
