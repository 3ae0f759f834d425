"""Cutting a lane graph to a box (`LaneGraph.crop`, which documents the rules): clip the lanes that leave
the box into pieces, resample the pieces, then put full lanes and pieces back in lane order with the
edges that survive. Counted skips go to the graph's `skips` (`cropped_short_pieces`, `cropped_edges`,
`cropped_lanes`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from topogpt.data.scene.geometry import clip_polylines, polyline_lengths, resample_polylines

if TYPE_CHECKING:
    from topogpt.data.scene.lane_graph import LaneGraph


def crop_graph(
    graph: LaneGraph, x_range: tuple[float, float], y_range: tuple[float, float], k: int, min_length: float
) -> LaneGraph:
    """`LaneGraph.crop` with k resolved and `min_length` already at least `MIN_LANE_LENGTH`."""
    m = graph.num_lanes
    if m == 0:
        return graph.resample(k)
    (x0, x1), (y0, y1) = x_range, y_range
    pts = graph.lanes
    inside = (pts[..., 0] >= x0) & (pts[..., 0] <= x1) & (pts[..., 1] >= y0) & (pts[..., 1] <= y1)  # (M, K)
    full = inside.all(axis=1)
    if full.all():
        return graph.resample(k)
    part = np.flatnonzero(~full)
    res, piece_lane, long_enough = _cut_pieces(graph, part, inside[part], x_range, y_range, k, min_length)
    skips = dict(graph.skips)
    n_short = int((~long_enough).sum())
    if n_short:
        skips["cropped_short_pieces"] = skips.get("cropped_short_pieces", 0) + n_short
    return _assemble(graph, k, inside, full, part, res, piece_lane, long_enough, skips)


def _cut_pieces(
    graph: LaneGraph,
    part: np.ndarray,
    inside: np.ndarray,
    x_range: tuple[float, float],
    y_range: tuple[float, float],
    k: int,
    min_length: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The inside pieces of lanes `part` (their (len(part), K) `inside` flags), resampled to k points.

    Returns:
        (P, k, C) pieces (C = 3 with z), (P,) index into `part` of each piece's lane, (P,) bool: at least
        `min_length` metres long.
    """
    (x0, x1), (y0, y1) = x_range, y_range
    pieces, piece_lane = clip_polylines(
        graph.lanes[part], None if graph.z is None else graph.z[part], x_range, y_range, inside
    )
    # pieces: list of flat points + offsets; piece_lane: index into `part` for every piece
    flat, offsets = pieces
    n_piece = len(offsets) - 1
    if n_piece:
        plen = polyline_lengths(flat, offsets)
        long_enough = plen >= min_length
        res = resample_polylines(flat, offsets, k)  # (P, k, C)
        res[..., 0] = np.clip(res[..., 0], x0, x1)
        res[..., 1] = np.clip(res[..., 1], y0, y1)
    else:
        long_enough = np.zeros(0, bool)
        res = np.zeros((0, k, 2 if graph.z is None else 3))
    return res, piece_lane, long_enough


def _assemble(
    graph: LaneGraph,
    k: int,
    inside: np.ndarray,
    full: np.ndarray,
    part: np.ndarray,
    res: np.ndarray,
    piece_lane: np.ndarray,
    long_enough: np.ndarray,
    skips: dict[str, int],
) -> LaneGraph:
    """Full lanes and the kept pieces in lane order (pieces in travel order), with the surviving edges."""
    m = graph.num_lanes
    # Assemble: full lanes first (resampled if k differs), then pieces, then restore lane order.
    full_idx = np.flatnonzero(full)
    full_g = graph.subset(full_idx).resample(k)
    piece_src = part[piece_lane][long_enough]  # original lane index of each kept piece
    res = res[long_enough]
    # Which kept piece starts at its lane's original start / ends at its lane's original end.
    lane_first_in = inside[:, 0]
    lane_last_in = inside[:, -1]
    order_src = np.concatenate([full_idx, piece_src])
    n_full = len(full_idx)
    # First / last piece of each lane among all pieces, before short ones were dropped.
    first_piece = _mark_run_ends(piece_lane, first=True)[long_enough]
    last_piece = _mark_run_ends(piece_lane, first=False)[long_enough]
    is_first = np.concatenate([np.ones(n_full, bool), first_piece])
    is_last = np.concatenate([np.ones(n_full, bool), last_piece])
    starts_at_start = is_first & lane_first_in[order_src]
    ends_at_end = is_last & lane_last_in[order_src]
    lanes_out = np.concatenate([full_g.lanes, res[..., :2].astype(np.float32)])
    z_out = None if graph.z is None else np.concatenate([full_g.z, res[..., 2].astype(np.float32)])
    # Stable order: by original lane index, pieces in travel order.
    order = np.argsort(order_src, kind="stable")
    order_src, starts_at_start, ends_at_end = order_src[order], starts_at_start[order], ends_at_end[order]
    lanes_out = lanes_out[order]
    z_out = None if z_out is None else z_out[order]
    # Edge remap: pred -> its piece ending at the original end; succ -> its piece starting at the start.
    end_piece = np.full(m, -1, np.int64)
    start_piece = np.full(m, -1, np.int64)
    pos = np.arange(len(order_src))
    end_piece[order_src[ends_at_end]] = pos[ends_at_end]
    start_piece[order_src[starts_at_start]] = pos[starts_at_start]
    e = graph.edges
    if len(e):
        e = np.stack([end_piece[e[:, 0]], start_piece[e[:, 1]]], axis=1)
        lost = (e < 0).any(axis=1)
        if lost.any():
            skips["cropped_edges"] = skips.get("cropped_edges", 0) + int(lost.sum())
        e = e[~lost]
    gone = m - len(np.unique(order_src))
    if gone:
        skips["cropped_lanes"] = skips.get("cropped_lanes", 0) + gone
    return graph._raw(
        np.ascontiguousarray(lanes_out),
        np.ascontiguousarray(e),
        z_out,
        None if graph.ids is None else graph.ids[order_src],
        None if graph.scores is None else graph.scores[order_src],
        graph.name,
        skips,
    )


def _mark_run_ends(run_key: np.ndarray, first: bool) -> np.ndarray:
    """Mark the first (or last) element of each run of equal `run_key` (pieces arrive grouped by lane)."""
    n = len(run_key)
    if n == 0:
        return np.zeros(0, bool)
    mark = np.ones(n, bool)
    if first:
        mark[1:] = run_key[1:] != run_key[:-1]
    else:
        mark[:-1] = run_key[1:] != run_key[:-1]
    return mark
