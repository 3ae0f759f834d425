"""Point coverage of generated lanes, which ignores lane identity (unlike the lane-level metrics).

The lane-level metrics need a generated lane to match a GT lane as a whole (same split at forks and merges,
same direction, Frechet within 1 / 2 / 3 m). Coverage asks only where the lanes are: the share of one set's
centreline points within a radius of the other set's polylines. `border_lanes` marks the lanes a scene's crop
cuts at the BEV border on both ends, to score them apart from those with an end inside the box.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from topogpt.data.scene.bev import BEVGrid
from topogpt.data.scene.lane_graph import LaneGraph


def near_polylines(points: np.ndarray, lanes: np.ndarray, radius: float, chunk: int = 1024) -> np.ndarray:
    """(P, 2) points, (M, K, 2) polylines -> (P,) bool: within `radius` metres of some segment.

    Points are taken `chunk` at a time, so memory stays O(chunk * M * K) for any scene size; a one-point
    polyline (K = 1) counts as a zero-length segment.
    """
    if len(points) == 0 or len(lanes) == 0:
        return np.zeros(len(points), bool)
    lanes = np.asarray(lanes, np.float64)
    if lanes.shape[1] == 1:
        lanes = np.repeat(lanes, 2, axis=1)
    a = lanes[:, :-1].reshape(-1, 2)  # (S, 2) segment starts
    ab = lanes[:, 1:].reshape(-1, 2) - a  # (S, 2)
    ab2 = np.maximum((ab * ab).sum(-1), 1e-12)  # (S,)
    out = np.empty(len(points), bool)
    for s in range(0, len(points), chunk):
        ap = np.asarray(points[s : s + chunk], np.float64)[:, None] - a[None]  # (p, S, 2)
        t = np.clip((ap * ab).sum(-1) / ab2, 0.0, 1.0)  # (p, S)
        out[s : s + chunk] = ((ap - t[..., None] * ab) ** 2).sum(-1).min(1) <= radius**2
    return out


def share_near(points_of: Sequence[LaneGraph], lanes_of: Sequence[LaneGraph], radius: float = 1.5) -> float:
    """Share of the lane points of `points_of` within `radius` of a lane of `lanes_of` (scene by scene)."""
    near = total = 0
    for a, b in zip(points_of, lanes_of, strict=True):
        near += int(near_polylines(a.lanes.reshape(-1, 2), b.lanes, radius).sum())
        total += a.lanes.shape[0] * a.lanes.shape[1]
    return near / max(1, total)


def point_coverage(preds: Sequence[LaneGraph], gts: Sequence[LaneGraph], radius: float = 1.5) -> tuple[float, float]:
    """(share of GT points within `radius` of a generated lane, share of generated points within it of GT)."""
    return share_near(gts, preds, radius), share_near(preds, gts, radius)


def border_lanes(graph: LaneGraph, bev: BEVGrid, tol: float = 0.1) -> np.ndarray:
    """(M,) bool: both ends of the lane within `tol` metres of the BEV border (where the scene crop cuts lanes)."""
    return (bev.border_gap(graph.lanes[:, [0, -1]]) <= tol).all(axis=-1)  # (M, 2 ends) -> (M,)
