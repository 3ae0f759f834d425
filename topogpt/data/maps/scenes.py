"""Scene retrieval: ego poses -> local lane-graph scenes (LaneGraph) from a merged GlobalMap.

1. Poses: the source's log poses when it has them (subsampled along each log by travelled distance,
   `subsample_log_poses`), otherwise sampled along the centerlines every `pose_spacing` metres with
   the lane heading (`sample_lane_poses`, Lanelet2), then thinned so no two kept poses are closer than
   `min_pose_distance` (`thin_poses`, greedy in a deterministic order).
2. For each pose, lanes within the radius of the BEV box's corner from a shapely STRtree (one bulk
   query for all poses), moved to the ego frame (x forward along the heading, y left), cropped to
   x_range x y_range (LaneGraph.crop), resampled to K points; edges survive when both joint ends
   are inside. More than `max_lanes` lanes: the farthest from the ego are dropped and counted.
3. Every scene is validated (finite, inside the range, edges valid, connected endpoints identical);
   a scene that fails is skipped and counted, never written.

Ego-frame transform: elementwise (no BLAS), so two identical map points stay identical, which keeps
the endpoints that merge.py snapped together identical in every scene.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import shapely
from scipy.spatial import cKDTree

from topogpt.data.maps.sources.base import GlobalMap
from topogpt.data.scene.bev import PAPER_BEV, BEVGrid, OnGrid
from topogpt.data.scene.lane_graph import LaneGraph

log = logging.getLogger(__name__)


@dataclass
class RetrievalConfig(OnGrid):
    """How scenes are cut (defaults: the paper's BEV box, K = 20, 120 lanes)."""

    #: The BEV grid whose box (x_range, y_range, metres) scenes are cut to; a DataModule prepares with its own.
    #: Only the box counts here: raster size and point bins do not change a scene.
    bev: BEVGrid = PAPER_BEV
    k: int = 20
    #: Lanelet2 (no logs): a pose every this many metres along every merged centerline.
    pose_spacing: float = 20.0
    #: Poses closer than this (metres) to an already kept pose are dropped.
    min_pose_distance: float = 10.0
    #: Scenes keep at most this many lanes (the nearest to the ego).
    max_lanes: int = 120
    #: Cropped pieces shorter than this (metres) are dropped (counted by LaneGraph.crop).
    min_piece_length: float = 0.25
    #: Map polylines are first simplified (Douglas-Peucker, endpoints kept) to this tolerance, metres:
    #: dense straight runs cost crop time and the K-point resampling would drop them anyway.
    simplify_tol: float = 0.01
    #: ... then densified to segments of at most this length (metres), which bounds the crop margin.
    max_segment: float = 5.0
    #: Skip scenes with fewer lanes than this.
    min_lanes: int = 1
    #: Also store the left/right lane boundaries (with mark types) of sources that have them.
    with_boundaries: bool = False

    def to_dict(self) -> dict[str, Any]:
        """The settings as JSON (stats.json `config.scene`, prepare's fingerprint and work units): the box as
        `x_range` / `y_range`, the keys a prepared dataset has always been described by, then the other fields."""
        d = asdict(self)
        d.pop("bev")
        return {"x_range": list(self.bev.x_range), "y_range": list(self.bev.y_range), **d}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RetrievalConfig:
        """The config of `to_dict` (the box becomes a BEVGrid with the default raster and bins)."""
        d = dict(d)
        box = BEVGrid(x_range=d.pop("x_range", PAPER_BEV.x_range), y_range=d.pop("y_range", PAPER_BEV.y_range))
        return cls(bev=box, **d)


def _count(skips: dict[str, int], reason: str, n: int = 1) -> None:
    if n:
        skips[reason] = skips.get(reason, 0) + int(n)


def densify(flat: np.ndarray, offsets: np.ndarray, max_segment: float) -> tuple[np.ndarray, np.ndarray]:
    """Insert points on every segment longer than `max_segment` (geometry unchanged); flat form in and out."""
    n_lane = len(offsets) - 1
    if n_lane == 0:
        return flat, offsets
    seg = np.diff(flat, axis=0)  # (N-1, 2)
    length = np.linalg.norm(seg, axis=1)
    valid = np.ones(len(seg), bool)
    valid[offsets[1:-1] - 1] = False  # segments joining two lanes
    n_sub = np.where(valid, np.maximum(np.ceil(length / max_segment), 1), 0).astype(np.int64)  # pieces per seg
    # Output: every point except lane ends emits n_sub points (itself + interior), lane ends emit 1.
    is_last = np.zeros(len(flat), bool)
    is_last[offsets[1:] - 1] = True
    emit = np.ones(len(flat), np.int64)
    emit[:-1] = np.where(is_last[:-1], 1, n_sub)
    src = np.repeat(np.arange(len(flat)), emit)
    first_of = np.repeat(np.cumsum(emit) - emit, emit)
    j = np.arange(len(src)) - first_of  # sub-index within the source point's segment
    nn = np.where(is_last[src], 1, np.append(n_sub, 1)[src])
    t = (j / np.maximum(nn, 1))[:, None]
    nxt = np.minimum(src + 1, len(flat) - 1)
    out = np.where(j[:, None] == 0, flat[src], flat[src] * (1 - t) + flat[nxt] * t)
    counts = np.add.reduceat(emit, offsets[:-1])
    new_offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    return out, new_offsets


def simplify(flat: np.ndarray, offsets: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Douglas-Peucker simplification of every polyline (shapely, vectorised); endpoints are kept exactly."""
    lane = np.repeat(np.arange(len(offsets) - 1), np.diff(offsets))
    lines = shapely.simplify(shapely.linestrings(flat, indices=lane), tol, preserve_topology=False)
    pts, idx = shapely.get_coordinates(lines, return_index=True)
    counts = np.bincount(idx, minlength=len(offsets) - 1)
    new_offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    # shapely keeps the end vertices; copy them from the input so they stay bit-identical.
    pts[new_offsets[:-1]] = flat[offsets[:-1]]
    pts[new_offsets[1:] - 1] = flat[offsets[1:] - 1]
    return pts, new_offsets


def sample_lane_poses(g: GlobalMap, spacing: float) -> np.ndarray:
    """(P, 3) poses (x, y, heading) every `spacing` metres along every lane, first at spacing / 2."""
    if g.num_lanes == 0:
        return np.zeros((0, 3))
    flat, offsets = g.flat()
    seg = np.linalg.norm(np.diff(flat, axis=0), axis=-1)
    seg[offsets[1:-1] - 1] = 0.0
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    start, end = cum[offsets[:-1]], cum[offsets[1:] - 1]
    length = end - start
    n = np.where(length > spacing / 2, np.floor((length - spacing / 2) / spacing) + 1, 0).astype(np.int64)
    lane = np.repeat(np.arange(g.num_lanes), n)
    k = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
    target = start[lane] + spacing / 2 + k * spacing
    j = np.searchsorted(cum, target, side="right") - 1
    j = np.clip(j, offsets[lane], offsets[lane + 1] - 2)
    span = cum[j + 1] - cum[j]
    w = np.where(span > 0, (target - cum[j]) / np.where(span > 0, span, 1.0), 0.0)[:, None]
    xy = flat[j] * (1 - w) + flat[j + 1] * w
    d = flat[j + 1] - flat[j]
    heading = np.arctan2(d[:, 1], d[:, 0])
    return np.concatenate([xy, heading[:, None]], axis=1)


def thin_poses(poses: np.ndarray, min_distance: float) -> np.ndarray:
    """Indices of poses kept by greedy thinning: in order, a pose is kept unless a kept one is within range."""
    if len(poses) == 0 or min_distance <= 0:
        return np.arange(len(poses))
    tree = cKDTree(poses[:, :2])
    pairs = tree.query_pairs(min_distance, output_type="ndarray")  # (Q, 2), i < j
    if len(pairs) == 0:
        return np.arange(len(poses))
    order = np.argsort(pairs[:, 0], kind="stable")
    pairs = pairs[order]
    starts = np.searchsorted(pairs[:, 0], np.arange(len(poses) + 1))
    dropped = np.zeros(len(poses), bool)
    for i in range(len(poses)):  # over poses (not points); each step is one vectorised slice
        if not dropped[i]:
            dropped[pairs[starts[i] : starts[i + 1], 1]] = True
    return np.flatnonzero(~dropped)


def subsample_log_poses(poses: np.ndarray, logs: list[str] | None, min_distance: float) -> np.ndarray:
    """Indices of log poses kept every `min_distance` metres of travel along each log (first pose kept)."""
    if len(poses) == 0:
        return np.zeros(0, np.int64)
    log_ids = np.zeros(len(poses), np.int64) if logs is None else np.unique(np.asarray(logs), return_inverse=True)[1]
    step = np.zeros(len(poses))
    step[1:] = np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1)
    new_log = np.ones(len(poses), bool)
    new_log[1:] = log_ids[1:] != log_ids[:-1]
    step[new_log] = 0.0
    cum = np.cumsum(step)
    cum -= np.maximum.accumulate(np.where(new_log, cum, 0.0))  # restart at every log
    bucket = np.floor(cum / max(min_distance, 1e-9)).astype(np.int64)
    key = np.stack([np.cumsum(new_log), bucket], axis=1)
    _, first = np.unique(key, axis=0, return_index=True)
    return np.sort(first)


def validate_scene(g: LaneGraph, x_range, y_range, atol: float = 1e-4) -> str | None:
    """None if the scene is valid, else the reason (finite, inside the range, edges, endpoints identical)."""
    lanes = g.lanes
    if not np.isfinite(lanes).all():
        return "nonfinite"
    if lanes.size and (
        (lanes[..., 0] < x_range[0] - atol).any()
        or (lanes[..., 0] > x_range[1] + atol).any()
        or (lanes[..., 1] < y_range[0] - atol).any()
        or (lanes[..., 1] > y_range[1] + atol).any()
    ):
        return "outside_range"
    e = g.edges
    if len(e):
        if ((e < 0) | (e >= g.num_lanes)).any() or (e[:, 0] == e[:, 1]).any():
            return "bad_edges"
        if not np.array_equal(lanes[e[:, 0], -1], lanes[e[:, 1], 0]):
            return "endpoints_not_identical"
    if g.num_lanes and (g.lengths() <= 0).any():
        return "zero_length_lane"
    return None


class SceneCutter:
    """Cuts scenes from one merged GlobalMap; build once per map, then call `poses()` and `cut()`."""

    def __init__(self, gmap: GlobalMap, cfg: RetrievalConfig | None = None) -> None:
        self.map = gmap
        self.cfg = cfg = cfg or RetrievalConfig()
        flat, offsets = gmap.flat()
        if cfg.simplify_tol > 0 and gmap.num_lanes:
            flat, offsets = simplify(flat, offsets, cfg.simplify_tol)
        self.flat, self.offsets = densify(flat, offsets, cfg.max_segment)
        counts = np.diff(self.offsets)
        self.lane_of_point = np.repeat(np.arange(gmap.num_lanes), counts)
        seglen = np.linalg.norm(np.diff(self.flat, axis=0), axis=1) if len(self.flat) > 1 else np.zeros(0)
        seglen[self.offsets[1:-1] - 1] = 0.0
        self.margin = float(seglen.max() if len(seglen) else 0.0) + 1e-3
        lines = shapely.linestrings(self.flat, indices=self.lane_of_point) if gmap.num_lanes else []
        self.tree = shapely.STRtree(lines)
        (x0, x1), (y0, y1) = cfg.bev.x_range, cfg.bev.y_range
        self.radius = float(np.hypot(max(abs(x0), abs(x1)), max(abs(y0), abs(y1)))) + 1e-3
        self.edges = gmap.edges[gmap.edges[:, 0] != gmap.edges[:, 1]] if len(gmap.edges) else gmap.edges
        self.skips: dict[str, int] = {}

    # ------------------------------------------------------------------ poses
    def poses(self) -> np.ndarray:
        """(P, 3) the poses of this map's scenes, deterministic."""
        g, cfg = self.map, self.cfg
        if g.poses is not None and len(g.poses):
            keep = subsample_log_poses(g.poses, g.pose_logs, cfg.min_pose_distance)
            return g.poses[keep]
        poses = sample_lane_poses(g, cfg.pose_spacing)
        return poses[thin_poses(poses, cfg.min_pose_distance)]

    # ------------------------------------------------------------------ scenes
    def query(self, poses: np.ndarray) -> list[np.ndarray]:
        """For each pose the (sorted) indices of lanes within the radius."""
        if len(poses) == 0 or self.map.num_lanes == 0:
            return [np.zeros(0, np.int64) for _ in range(len(poses))]
        pts = shapely.points(poses[:, :2])
        pi, li = self.tree.query(pts, predicate="dwithin", distance=self.radius)
        order = np.lexsort((li, pi))
        pi, li = pi[order], li[order]
        bounds = np.searchsorted(pi, np.arange(len(poses) + 1))
        return [li[bounds[i] : bounds[i + 1]].astype(np.int64) for i in range(len(poses))]

    def cut(self, pose: np.ndarray, lanes: np.ndarray, name: str = "") -> LaneGraph | None:
        """The scene at `pose` (x, y, heading) from candidate lane indices; None (counted) when skipped."""
        cfg = self.cfg
        (x0, x1), (y0, y1) = cfg.bev.x_range, cfg.bev.y_range
        off = self.offsets
        counts = off[lanes + 1] - off[lanes]
        # Flat index of every point of the candidate lanes.
        first_local = np.cumsum(counts) - counts
        idx = np.repeat(off[lanes] - first_local, counts) + np.arange(counts.sum())
        c, s = np.cos(pose[2]), np.sin(pose[2])
        dx = self.flat[idx, 0] - pose[0]
        dy = self.flat[idx, 1] - pose[1]
        ex = c * dx + s * dy
        ey = c * dy - s * dx
        m = self.margin
        near = (ex >= x0 - m) & (ex <= x1 + m) & (ey >= y0 - m) & (ey <= y1 + m)
        local = np.arange(len(idx))
        big = np.iinfo(np.int64).max
        if len(idx) == 0:
            _count(self.skips, "empty_scene")
            return None
        lo = np.minimum.reduceat(np.where(near, local, big), first_local)
        hi = np.maximum.reduceat(np.where(near, local, -1), first_local)
        has = hi >= 0
        if not has.any():
            _count(self.skips, "empty_scene")
            return None
        lane_start, lane_end = first_local[has], first_local[has] + counts[has] - 1
        lo = np.maximum(lo[has] - 1, lane_start)
        hi = np.minimum(hi[has] + 1, lane_end)
        sel = lanes[has]
        span = hi - lo + 1
        kmax = int(span.max())
        gather = np.minimum(lo[:, None] + np.arange(kmax)[None, :], hi[:, None])  # pad by repeating the end
        pts = np.stack([ex[gather], ey[gather]], axis=-1)  # (M, kmax, 2)
        trimmed_start = lo > lane_start
        trimmed_end = hi < lane_end
        # Edges among the selected lanes; a joint whose end was trimmed away lies outside the box anyway.
        pos = np.full(self.map.num_lanes, -1, np.int64)
        pos[sel] = np.arange(len(sel))
        e = pos[self.edges] if len(self.edges) else np.zeros((0, 2), np.int64)
        if len(e):
            e = e[(e >= 0).all(axis=1)]
            e = e[~trimmed_end[e[:, 0]] & ~trimmed_start[e[:, 1]]]
        g = LaneGraph._raw(pts, np.ascontiguousarray(e), None, self.map.ids[sel], None, name, {})
        g = g.crop(cfg.bev.x_range, cfg.bev.y_range, k=cfg.k, min_length=cfg.min_piece_length)
        for reason, n in g.skips.items():
            _count(self.skips, reason, n)
        g.skips = {}
        if g.num_lanes > cfg.max_lanes:
            _count(self.skips, "lanes_over_cap", g.num_lanes - cfg.max_lanes)
            near_first = np.argsort(g.distance_to_origin(), kind="stable")[: cfg.max_lanes]
            g = g.subset(np.sort(near_first))
        if g.num_lanes < cfg.min_lanes:
            _count(self.skips, "empty_scene")
            return None
        g.lanes = np.ascontiguousarray(g.lanes, dtype=np.float32)
        bad = validate_scene(g, cfg.bev.x_range, cfg.bev.y_range)
        if bad is not None:
            _count(self.skips, f"invalid_scene_{bad}")
            log.warning("%s: scene %s skipped: %s", self.map.name, name, bad)
            return None
        return g

    def boundaries(self, pose: np.ndarray, lane_ids: np.ndarray) -> dict[str, np.ndarray | str]:
        """Left / right boundaries of the map lanes `lane_ids` in the ego frame, clipped to the BEV box.

        Returns flat arrays (a boundary that leaves and re-enters the box gives several parts):
        `bound_ids` (B,) the distinct lane ids; per side s in (left, right): `{s}_points` (N, 2) float32,
        `{s}_offsets` (P + 1,) int64, `{s}_part` (P,) int64 index into `bound_ids`; `{s}_marks`: the B
        mark types joined by newlines.
        """
        g = self.map
        if not g.has_boundaries:
            return {}
        if not hasattr(self, "_bound_lines"):
            self._index_of_id = {int(i): k for k, i in enumerate(g.ids)}
            self._bound_lines = {
                side: np.array([shapely.LineString(b) if len(b) >= 2 else None for b in getattr(g, side)], dtype=object)
                for side in ("left", "right")
            }
        uniq = np.unique(np.asarray(lane_ids, dtype=np.int64))
        idx = np.array([self._index_of_id[int(i)] for i in uniq], dtype=np.int64)
        c, s = np.cos(pose[2]), np.sin(pose[2])
        (x0, x1), (y0, y1) = self.cfg.bev.x_range, self.cfg.bev.y_range

        def to_ego(xy: np.ndarray) -> np.ndarray:
            dx, dy = xy[:, 0] - pose[0], xy[:, 1] - pose[1]
            return np.stack([c * dx + s * dy, c * dy - s * dx], axis=1)

        out: dict[str, np.ndarray | str] = {"bound_ids": uniq}
        for side in ("left", "right"):
            lines = self._bound_lines[side][idx]
            has = np.array([ln is not None for ln in lines], dtype=bool)
            geoms = np.array([None] * len(lines), dtype=object)
            if has.any():
                geoms[has] = shapely.clip_by_rect(shapely.transform(lines[has], to_ego), x0, y0, x1, y1)
            parts, owner = shapely.get_parts(geoms, return_index=True)
            keep = shapely.get_num_coordinates(parts) >= 2 if len(parts) else np.zeros(0, bool)
            parts, owner = parts[keep], owner[keep]
            pts, pidx = (
                shapely.get_coordinates(parts, return_index=True)
                if len(parts)
                else (np.zeros((0, 2)), np.zeros(0, np.int64))
            )
            counts = np.bincount(pidx, minlength=len(parts)) if len(parts) else np.zeros(0, np.int64)
            out[f"{side}_points"] = pts.astype(np.float32).reshape(-1, 2)
            out[f"{side}_offsets"] = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
            out[f"{side}_part"] = owner.astype(np.int64)
            marks = getattr(g, f"{side}_marks") or []
            out[f"{side}_marks"] = "\n".join(marks[i] for i in idx) if marks else ""
        return out

    def scenes(self, poses: np.ndarray, pose_ids: np.ndarray | None = None) -> Iterator[tuple[int, LaneGraph]]:
        """(pose id, scene) for every pose that yields a valid scene."""
        pose_ids = np.arange(len(poses)) if pose_ids is None else pose_ids
        for pid, pose, cand in zip(pose_ids, poses, self.query(poses), strict=False):
            g = self.cut(pose, cand, name=f"{self.map.name}/{int(pid):06d}")
            if g is not None:
                yield int(pid), g
