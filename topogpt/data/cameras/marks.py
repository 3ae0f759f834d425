"""Lane markings of a rendered scene: the mark class of every boundary sample (given or inferred), the
lane areas the inference reads, and the stop lines.

Lane markings. A source's mark types are used where it has them (`solid`, `dashed`, `none`, and the
Lanelet2 / AV2 / nuPlan spellings in `MARK_TYPES`). Where it has none (the CARLA towns' OSM carries
none), they are inferred from the lane areas, sampled a little outside every boundary: nothing there
-> the road edge, solid; one lane going the same way -> dashed; one lane going the other way ->
the centre line (solid, yellow); several lanes or a lane that also covers the inside -> overlapping lane
areas of a junction, no marking. A stop line crosses the end of every lane that leads into a
junction lane. Sources without boundaries get them from the centerlines, offset by half the lane width.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from topogpt.data.cameras.road import _ONE, _SHIFT, RenderConfig, RoadScene
from topogpt.data.scene.geometry import resample_flat

NONE, SOLID, DASHED, CENTRE = 0, 1, 2, 3  # CENTRE: a solid line between opposite directions (yellow)
UNKNOWN = -1
#: Source mark-type strings -> NONE / SOLID / DASHED / CENTRE; anything else (e.g. "unknown") is inferred.
MARK_TYPES: dict[str, int] = {
    "none": NONE,
    "virtual": NONE,
    "curbstone": SOLID,
    "road_border": SOLID,
    "solid": SOLID,
    "solid_solid": SOLID,
    "line_thin:solid": SOLID,
    "line_thick:solid": SOLID,
    "line_thin:solid_solid": SOLID,
    "dashed": DASHED,
    "line_thin:dashed": DASHED,
    "line_thick:dashed": DASHED,
    "dashed_solid": DASHED,
    "solid_dashed": SOLID,
    "solid_white": SOLID,
    "solid_yellow": CENTRE,
    "double_solid_yellow": CENTRE,
    "double_solid_white": SOLID,
    "dashed_white": DASHED,
    "dashed_yellow": DASHED,
    "double_dash_yellow": DASHED,
    "double_dash_white": DASHED,
}


def mark_class(mark: str) -> int:
    """NONE / SOLID / DASHED / CENTRE for a source's mark type, UNKNOWN (infer it) for anything else."""
    return MARK_TYPES.get(str(mark).strip().lower(), UNKNOWN)


def lane_polygons(lanes: np.ndarray, half_width: float) -> np.ndarray:
    """(M, 2K, 2) lane areas: each centerline offset `half_width` to its left, then back along its right."""
    lanes = np.asarray(lanes, np.float64)
    d = np.gradient(lanes, axis=1)
    d /= np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-9)
    normal = np.stack([-d[..., 1], d[..., 0]], axis=-1) * half_width
    return np.concatenate([lanes + normal, (lanes - normal)[:, ::-1]], axis=1)


@dataclass
class Marks:
    """The boundary samples of a scene and their mark classes.

    Attributes:
        points: (P, 2) samples every `step` metres along every boundary part.
        part: (P,) the boundary part of each sample; lane: (P,) its lane (-1: none).
        cls: (P,) NONE / SOLID / DASHED / CENTRE.
        arc: (P,) arc length along its part, metres.
        junction: (M,) lanes inside a junction (the source's flags or inferred).
    """

    points: np.ndarray
    part: np.ndarray
    lane: np.ndarray
    cls: np.ndarray
    arc: np.ndarray
    junction: np.ndarray

    def runs(self, dash: tuple[float, float], points: np.ndarray | None = None) -> tuple[list[np.ndarray], np.ndarray]:
        """Polylines to paint, each of one class: solid runs whole, dashed ones cut into dashes
        (`dash` = (on, off) metres by arc length). Returns (runs, their classes); the runs are slices of
        `points` (default: the samples; e.g. their texel coordinates, converted once)."""
        if len(self.points) < 2:
            return [], np.zeros(0, np.int64)
        valid = self.part[1:] == self.part[:-1]  # segment i joins samples i and i + 1
        c = self.cls[:-1]
        on, off = dash
        drawn = valid & (c != NONE) & ((c != DASHED) | ((self.arc[:-1] % (on + off)) < on))
        start = drawn.copy()
        start[1:] &= ~drawn[:-1] | (c[1:] != c[:-1]) | ~valid[:-1]
        first = np.flatnonzero(start)
        # a run ends at the segment before the next run starts or where drawing stops
        stop = drawn.copy()
        stop[:-1] &= ~(drawn[1:] & ~start[1:])
        last = np.flatnonzero(stop)
        pts = self.points if points is None else points
        return [pts[a : b + 2] for a, b in zip(first, last, strict=True)], c[first]


def tangents_flat(points: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Unit tangents (P, 2) of flat polylines: central differences inside, one-sided at the ends."""
    counts = np.asarray(counts, np.int64)
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    last = first + counts - 1
    i = np.arange(len(points))
    part = np.repeat(np.arange(len(counts)), counts)
    nxt, prv = np.minimum(i + 1, last[part]), np.maximum(i - 1, first[part])
    d = points[nxt] - points[prv]
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)


def _stack_bounds(scene: RoadScene, cfg: RenderConfig) -> tuple[list, np.ndarray, np.ndarray]:
    """The boundary parts (given, or the centerlines offset by half the lane width) and their samples
    every `step` metres, flat: (parts, points (Q, 2), counts (n,))."""
    if scene.bounds is not None:
        parts = [b for b in scene.bounds if len(b[0]) >= 2]
        if not parts:
            return [], np.zeros((0, 2)), np.zeros(0, np.int64)
        flat = np.concatenate([np.asarray(b[0], np.float64) for b in parts])
        counts = np.array([len(b[0]) for b in parts])
    else:
        lanes = np.asarray(scene.lanes, np.float64)
        m, k = lanes.shape[:2]
        if m == 0:
            return [], np.zeros((0, 2)), np.zeros(0, np.int64)
        poly = lane_polygons(lanes, cfg.lane_width / 2)
        left, right = poly[:, :k], poly[:, k:][:, ::-1]
        flat = np.stack([left, right], axis=1).reshape(-1, 2)
        counts = np.full(2 * m, k)
        parts = [(None, side, i, "unknown") for i in range(m) for side in ("left", "right")]
    pts, n = resample_flat(flat, counts, cfg.step)
    return parts, pts, n


def lane_areas(lanes: np.ndarray, cfg: RenderConfig, cell: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) uint8 number of lanes covering each `cell`-metre cell of the BEV box and (rows,
    cols, 2) the unit heading (start to end) of the last lane drawn over it. Lane areas are
    `lane_polygons` 0.3 m narrower on each side than `lane_width` (so that neighbours do not touch);
    cell (r, c) is centred on y0 + (r + 0.5) cell, x0 + (c + 0.5) cell."""
    (x0, x1), (y0, y1) = cfg.x_range, cfg.y_range
    shape = (int(np.ceil((y1 - y0) / cell)), int(np.ceil((x1 - x0) / cell)))
    count = np.zeros(shape, np.uint8)
    heading = np.zeros((*shape, 2), np.float32)
    lanes = np.asarray(lanes, np.float64)
    if not len(lanes):
        return count, heading
    polys = (lane_polygons(lanes, cfg.lane_width / 2 - 0.3) - [x0, y0]) / cell - 0.5  # (M, 2K, 2) cells
    lo = np.maximum(np.floor(polys.min(1)).astype(int), 0)
    hi = np.minimum(np.ceil(polys.max(1)).astype(int) + 1, [shape[1], shape[0]])
    d = lanes[:, -1] - lanes[:, 0]
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    fixed = np.round(polys * _ONE).astype(np.int32)
    buf = np.zeros(shape, np.uint8)
    for i in np.flatnonzero((hi > lo).all(1)):  # one cv2 call per lane: the areas add up
        roi = (slice(lo[i, 1], hi[i, 1]), slice(lo[i, 0], hi[i, 0]))
        sub = buf[roi]
        sub[:] = 0
        cv2.fillPoly(sub, [fixed[i] - (lo[i] * _ONE).astype(np.int32)], 1, cv2.LINE_8, _SHIFT)
        count[roi] += sub
        heading[roi][sub > 0] = d[i]
    return count, heading


def infer_marks(scene: RoadScene, cfg: RenderConfig) -> Marks:
    """Mark classes of every boundary sample: the source's, else inferred (module docstring)."""
    parts, flat, n = _stack_bounds(scene, cfg)
    m = len(scene.lanes)
    if not parts:
        z = np.zeros(0, np.int64)
        junc = np.zeros(m, bool) if scene.is_intersection is None else np.asarray(scene.is_intersection, bool)
        return Marks(np.zeros((0, 2)), z, z, z, np.zeros(0), junc)
    part = np.repeat(np.arange(len(parts)), n)
    lane = np.array([int(b[2]) for b in parts])[part]
    given = np.array([mark_class(b[3]) for b in parts])[part]
    seg = np.linalg.norm(np.diff(flat, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(np.where(part[1:] == part[:-1], seg, 0.0))])
    first = np.concatenate([[0], np.cumsum(n)[:-1]])
    arc -= np.repeat(arc[first], n)
    cls = given.copy()
    unknown = given == UNKNOWN
    if unknown.any():
        tang = tangents_flat(flat, n)
        side = np.array([1.0 if b[1] == "left" else -1.0 for b in parts])[part]
        outward = side[:, None] * np.stack([-tang[:, 1], tang[:, 0]], axis=1)
        cell = 0.5
        count, heading = lane_areas(scene.lanes, cfg, cell)
        (x0, _), (y0, _) = cfg.x_range, cfg.y_range
        off = min(0.9, cfg.lane_width / 4)

        def sample(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            col = np.floor((xy[:, 0] - x0) / cell).astype(np.int64)
            row = np.floor((xy[:, 1] - y0) / cell).astype(np.int64)
            inside = (col >= 0) & (col < count.shape[1]) & (row >= 0) & (row < count.shape[0])
            col, row = np.where(inside, col, 0), np.where(inside, row, 0)
            return np.where(inside, count[row, col], 0), heading[row, col]

        n_out, h_out = sample(flat + off * outward)
        n_in, _ = sample(flat - off * outward)
        guess = np.where(n_out == 0, SOLID, np.where((h_out * tang).sum(1) > 0, DASHED, CENTRE))
        guess[(n_out >= 2) | (n_in >= 2)] = NONE
        cls[unknown] = guess[unknown]
    if scene.is_intersection is not None:
        junction = np.asarray(scene.is_intersection, bool).reshape(m)
    else:
        ok = lane >= 0
        total = np.bincount(lane[ok], minlength=m)
        none = np.bincount(lane[ok & (cls == NONE)], minlength=m)
        junction = (none * 2 >= total) & (total > 0)
    if m:
        cls[(lane >= 0) & junction[np.clip(lane, 0, m - 1)] & unknown] = NONE
    return Marks(flat, part, lane, cls, arc, junction)


def stop_lines(scene: RoadScene, junction: np.ndarray, cfg: RenderConfig) -> np.ndarray:
    """(L, 2, 2) stop lines: across the end of every lane outside a junction that leads into one."""
    e = np.asarray(scene.edges, np.int64).reshape(-1, 2)
    if not len(e) or not junction.any():
        return np.zeros((0, 2, 2))
    entry = np.unique(e[junction[e[:, 1]] & ~junction[e[:, 0]], 0])
    lanes = np.asarray(scene.lanes, np.float64)[entry]
    end, t = lanes[:, -1], lanes[:, -1] - lanes[:, -2]
    t = t / np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-9)
    normal = np.stack([-t[:, 1], t[:, 0]], axis=1) * (cfg.lane_width / 2 - 0.15)
    back = end - t * cfg.stop_line_width / 2
    return np.stack([back + normal, back - normal], axis=1)
