"""Camera images rendered from a lane-graph scene: a ground texture in the ego frame, warped into every camera.

A scene (`RoadScene`: lane centerlines, their successor edges and, where the source has them, the lane
boundaries with mark types) is drawn once as a top-down ground texture over the BEV box (`GroundTexture`,
`res` metres per texel, texel (row, col) centred on y0 + (row + 0.5) res, x0 + (col + 0.5) res, as the
scene raster lays out y and x): off-road ground, the road surface (every lane's centerline swept to
the lane width), lane markings and stop lines, each with noise. Every camera then sees the road plane
through one homography (`ground_homography`, cv2.warpPerspective), the sky above its horizon line,
simple 3-D vehicles standing on lanes (painted far to near, so they hide the road behind them) and
per-frame photometric variety. Everything random comes from one seed.

Lane markings. A source's mark types are used where it has them (`solid`, `dashed`, `none`, and the
Lanelet2 / AV2 / nuPlan spellings in `MARK_TYPES`). Where it has none (the CARLA towns' OSM carries
none), they are inferred from the lane areas, sampled a little outside every boundary: nothing there
-> the road edge, solid; one lane going the same way -> dashed; one lane going the other way ->
the centre line (solid, yellow); several lanes or a lane that also covers the inside -> overlapping lane
areas of a junction, no marking. A stop line crosses the end of every lane that leads into a
junction lane. Sources without boundaries get them from the centerlines, offset by half the lane width.

Pixels follow `CameraRig`: pixel (u, v) of `CameraRig.project` is the column and row whose centre is
at integer coordinates, as OpenCV draws and warps. Geometry: the paint of a marking lies within 0.03 m
of its ego position in the texture and, in every camera where a texel covers at least half a pixel,
within a pixel of its projection (tests/unit/data/test_render.py). Farther away the warp samples the
texture point-wise (no mip-mapping), so thin far markings alias (shimmer by up to a pixel).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from topogpt.data.scene.bev import PAPER_BEV
from topogpt.data.cameras.rig import CameraRig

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
_SHIFT = 4  # cv2 fixed-point bits for sub-texel drawing
_ONE = 1 << _SHIFT


def mark_class(mark: str) -> int:
    """NONE / SOLID / DASHED / CENTRE for a source's mark type, UNKNOWN (infer it) for anything else."""
    return MARK_TYPES.get(str(mark).strip().lower(), UNKNOWN)


@dataclass
class RoadScene:
    """What is drawn: one scene in the ego frame (metres).

    Args:
        lanes: (M, K, 2) centerlines along the travel direction.
        edges: (E, 2) (predecessor, successor) lane indices.
        bounds: boundary parts (points (n >= 2, 2) along the travel direction, side "left" / "right",
            the index of its lane or -1, the source's mark type); None: offset the centerlines.
        is_intersection: (M,) lanes inside a junction, if the source flags them (else inferred).
    """

    lanes: np.ndarray
    edges: np.ndarray
    bounds: list[tuple[np.ndarray, str, int, str]] | None = None
    is_intersection: np.ndarray | None = None


@dataclass
class RenderConfig:
    """Appearance and randomisation of rendered frames (defaults: a CPU main job's 1/8-scale cameras)."""

    x_range: tuple[float, float] = PAPER_BEV.x_range
    y_range: tuple[float, float] = PAPER_BEV.y_range
    #: Texture metres per texel.
    res: float = 0.125
    #: Lane width for the road surface, the inferred boundaries and the inference offsets, metres.
    lane_width: float = 3.6
    #: Marking width, metres; dash length and gap, metres; stop-line width, metres.
    mark_width: float = 0.15
    dash: tuple[float, float] = (3.0, 6.0)
    stop_line_width: float = 0.4
    #: Boundary sampling step for the mark inference and the dashes, metres.
    step: float = 1.0
    #: Vehicles per frame, drawn uniformly from this range (inclusive); none within `ego_clearance` m.
    vehicles: tuple[int, int] = (0, 8)
    ego_clearance: float = 6.0
    #: Photometric variety: global brightness (multiplicative, +-), per-camera exposure (+-), white
    #: balance per channel (+-); texture noise amplitude (grey levels).
    brightness: float = 0.25
    exposure: float = 0.1
    white_balance: float = 0.06
    noise: float = 8.0

    @property
    def texture_shape(self) -> tuple[int, int]:
        """(rows, cols) of the ground texture: rows along y, columns along x."""
        (x0, x1), (y0, y1) = self.x_range, self.y_range
        return int(round((y1 - y0) / self.res)), int(round((x1 - x0) / self.res))


# ----------------------------------------------------------------------------------------- geometry
def texel_to_ground(cfg: RenderConfig) -> np.ndarray:
    """(3, 3) texture (col, row, 1) -> ground (x, y, 1): texel centres at x0 + (col + 0.5) res."""
    r, x0, y0 = cfg.res, cfg.x_range[0], cfg.y_range[0]
    return np.array([[r, 0.0, x0 + 0.5 * r], [0.0, r, y0 + 0.5 * r], [0.0, 0.0, 1.0]])


def ground_homography(rig: CameraRig, cfg: RenderConfig) -> np.ndarray:
    """(S, 3, 3) texture (col, row, 1) -> pixel (u w, v w, w) of every camera, on the plane z = ground_z.

    A road point (x, y, g): p_cam = R^T ((x, y, g) - t) = R^T [e1 e2 (g e3 - t)] (x, y, 1), so the
    plane -> pixel map is K R^T [e1 e2 (g e3 - t)].
    """
    e2c = rig.ego_to_cam
    cols = e2c[:, :3, :3].copy()  # R^T e1, R^T e2 in its first two columns
    cols[:, :, 2] = rig.ground_z * e2c[:, :3, 2] + e2c[:, :3, 3]  # R^T (g e3 - t)
    return np.einsum("sij,sjk,kl->sil", rig.intrinsics, cols, texel_to_ground(cfg))


def horizon(rig: CameraRig) -> np.ndarray:
    """(S, 3) lines (a, b, c): a u + b v + c > 0 where a pixel's ray points up (above the horizon)."""
    up_cam = rig.ego_to_cam[:, :3, 2]  # ego +z in camera coordinates
    return np.einsum("sji,sj->si", np.linalg.inv(rig.intrinsics), up_cam)


def _half_plane_polygon(line: np.ndarray, h: int, w: int) -> np.ndarray | None:
    """The part of the image rectangle where a u + b v + c > 0, as a polygon (n, 2), or None."""
    corners = np.array([[-1.0, -1.0], [w, -1.0], [w, h], [-1.0, h]])
    val = corners @ line[:2] + line[2]
    out = []
    for i in range(4):  # Sutherland-Hodgman, one clip plane, four edges
        p, q, vp, vq = corners[i], corners[(i + 1) % 4], val[i], val[(i + 1) % 4]
        if vp > 0:
            out.append(p)
        if (vp > 0) != (vq > 0):
            out.append(p + (q - p) * (vp / (vp - vq)))
    return np.array(out) if len(out) >= 3 else None


# ------------------------------------------------------------------------------------ the texture
@lru_cache(maxsize=4)
def _noise_tile(shape: tuple[int, int], seed: int = 12345) -> np.ndarray:
    """A fixed (2 rows, 2 cols) uint8 noise tile around 128 (grain plus blotches, spread about 32 grey
    levels, at most 80), twice `shape`; every frame crops `shape` out of it at a random offset."""
    rng = np.random.default_rng(seed)
    big = (2 * shape[0], 2 * shape[1])
    fine = rng.normal(0.0, 1.0, big).astype(np.float32)
    small = rng.normal(0.0, 1.0, (big[0] // 16 + 1, big[1] // 16 + 1)).astype(np.float32)
    coarse = cv2.resize(small, big[::-1], interpolation=cv2.INTER_CUBIC)
    grey = np.clip(128 + 32 * np.clip(0.5 * fine + 0.8 * coarse, -2.5, 2.5), 0, 255).astype(np.uint8)
    grey.setflags(write=False)
    return grey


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


def resample_flat(points: np.ndarray, counts: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Polylines given flat ((P, 2) points, (n,) point counts >= 2) resampled every `step` metres of arc,
    both ends kept, all at once. Returns (points (Q, 2), (n,) new counts)."""
    counts = np.asarray(counts, np.int64)
    n = len(counts)
    part = np.repeat(np.arange(n), counts)
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    same = part[1:] == part[:-1]
    arc = np.concatenate([[0.0], np.cumsum(np.where(same, seg, 0.0))])
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    last = first + counts - 1
    start, total = arc[first], arc[last] - arc[first]
    new = np.maximum(2, np.ceil(total / step).astype(np.int64) + 1)
    owner = np.repeat(np.arange(n), new)
    j = np.arange(new.sum()) - np.repeat(np.cumsum(new) - new, new)
    target = start[owner] + total[owner] * j / (new[owner] - 1)
    # global arc is non-decreasing across parts (a part's start equals the previous part's end), so one
    # searchsorted finds each target's segment; clamp it into its own part
    k = np.clip(np.searchsorted(arc, target, side="right") - 1, first[owner], np.maximum(last[owner] - 1, first[owner]))
    span = arc[k + 1] - arc[k]
    f = np.clip(np.divide(target - arc[k], span, out=np.zeros_like(target), where=span > 0), 0.0, 1.0)
    out = points[k] + f[:, None] * (points[k + 1] - points[k])
    return out, new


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


def to_texels(xy: np.ndarray, cfg: RenderConfig) -> np.ndarray:
    """Ground points (..., 2) -> texture (col, row), floating (texel centres at integers)."""
    return np.stack([(xy[..., 0] - cfg.x_range[0]) / cfg.res - 0.5, (xy[..., 1] - cfg.y_range[0]) / cfg.res - 0.5], -1)


def _fixed(xy: np.ndarray, cfg: RenderConfig) -> np.ndarray:
    return np.round(to_texels(xy, cfg) * _ONE).astype(np.int32)


#: Grey levels of the ground texture's classes. The texture is one channel: a frame's palette maps each level
#: band to its colour (`Palette.lut`) and noise moves a texel within its band (brightness, at most 20 levels).
#: The warp's interpolation at a class edge runs between two bands: off-road darkens towards the road and
#: asphalt brightens towards paint, so a road edge gets a faint dark rim (a kerb's shadow), never a bright one.
OFFROAD, ASPHALT, WHITE, YELLOW = 48, 120, 205, 245
_KNOTS = (28.0, 68.0, 100.0, 140.0, 180.0, 215.0, 240.0, 255.0)


@dataclass
class Palette:
    """The colours of one frame (RGB, 0..255)."""

    offroad: np.ndarray
    asphalt: float
    paint: float
    sky: np.ndarray

    @classmethod
    def draw(cls, rng: np.random.Generator) -> Palette:
        grounds = np.array([[86, 110, 62], [118, 112, 98], [140, 136, 128], [104, 96, 80]], np.float32)
        skies = np.array([[150, 185, 225], [200, 205, 212], [120, 150, 200]], np.float32)
        return cls(
            offroad=grounds[rng.integers(len(grounds))] * np.float32(rng.uniform(0.85, 1.15)),
            asphalt=float(rng.uniform(55, 105)),
            paint=float(rng.uniform(165, 235)),
            sky=skies[rng.integers(len(skies))] * np.float32(rng.uniform(0.85, 1.1)),
        )

    def table(self) -> np.ndarray:
        """(256, 3) float RGB of every texture grey level (see `lut`)."""
        white = np.array([1.0, 1.0, 0.97]) * self.paint
        yellow = np.array([0.95, 0.78, 0.25]) * self.paint
        asphalt = np.full(3, self.asphalt)
        knots = np.array(_KNOTS)
        colours = np.stack(
            [self.offroad * 1.2, self.offroad * 0.8, asphalt * 0.8, asphalt * 1.2, white * 0.9, white, yellow, yellow]
        )
        grey = np.arange(256.0)
        return np.stack([np.interp(grey, knots, colours[:, c]) for c in range(3)], axis=1)

    def lut(self, gain: np.ndarray | float = 1.0, table: np.ndarray | None = None) -> np.ndarray:
        """(256, 1, 3) uint8 table for cv2.LUT: texture grey level -> RGB, times `gain` (per channel or one
        number); `table`: this palette's `table()`, if computed already."""
        base = self.table() if table is None else table
        return np.clip(base * gain, 0, 255).astype(np.uint8)[:, None, :]


def draw_texture(
    scene: RoadScene,
    cfg: RenderConfig,
    rng: np.random.Generator,
    palette: Palette | None = None,
    marks: Marks | None = None,
) -> np.ndarray:
    """The (rows, cols) uint8 grey-level ground texture of a scene (rows along y, columns along x): the class
    levels OFFROAD / ASPHALT (with noise) / WHITE / YELLOW; `texture_rgb` colours it."""
    shape = cfg.texture_shape
    r0, c0 = (int(x) for x in rng.integers(0, shape, 2))
    noise = _noise_tile(shape)[r0 : r0 + shape[0], c0 : c0 + shape[1]]
    tex = np.full(shape, OFFROAD, np.uint8)
    lanes = np.asarray(scene.lanes, np.float64)
    for poly in _fixed(lane_polygons(lanes, cfg.lane_width / 2 + 0.2), cfg) if len(lanes) else []:
        cv2.fillPoly(tex, [poly], ASPHALT, cv2.LINE_8, _SHIFT)  # one call per lane: a union
    a = cfg.noise / 32.0  # the tile's spread is 32 grey levels around 128, at most 2.5 of them
    tex = cv2.addWeighted(tex, 1.0, noise, a, -128.0 * a)
    marks = infer_marks(scene, cfg) if marks is None else marks
    runs, classes = marks.runs(cfg.dash, _fixed(marks.points, cfg))
    mw = max(2, int(round(cfg.mark_width / cfg.res)))
    for klass, level in ((SOLID, WHITE), (DASHED, WHITE), (CENTRE, YELLOW)):
        sel = [r for r, c in zip(runs, classes, strict=True) if c == klass]
        if sel:
            cv2.polylines(tex, sel, False, level, mw, cv2.LINE_AA, _SHIFT)
    stops = stop_lines(scene, marks.junction, cfg)
    if len(stops):
        sw = max(1, int(round(cfg.stop_line_width / cfg.res)))
        cv2.polylines(tex, list(_fixed(stops, cfg)), False, WHITE, sw, cv2.LINE_AA, _SHIFT)
    return tex


def texture_rgb(texture: np.ndarray, palette: Palette) -> np.ndarray:
    """A grey-level texture (`draw_texture`) in a palette's colours: (rows, cols, 3) uint8 RGB."""
    return cv2.LUT(cv2.cvtColor(texture, cv2.COLOR_GRAY2RGB), palette.lut())


# ------------------------------------------------------------------------------------- vehicles
#: Box corners (8, 3) of a unit vehicle (x forward, y left, z up, on the ground) and its 6 faces.
_CORNERS = np.array([[x, y, z] for x in (0.5, -0.5) for y in (0.5, -0.5) for z in (0.0, 1.0)])
_FACES = np.array([[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [1, 3, 7, 5], [0, 4, 6, 2]])
_FACE_NORMALS = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], np.float64)


def place_vehicles(scene: RoadScene, cfg: RenderConfig, rng: np.random.Generator) -> np.ndarray:
    """(V, 7) vehicles (x, y, heading, length, width, height, shade) standing on random lane points,
    none within `ego_clearance` of the ego and no two closer than 7 m."""
    lanes = np.asarray(scene.lanes, np.float64)
    want = int(rng.integers(cfg.vehicles[0], cfg.vehicles[1] + 1))
    if want == 0 or not len(lanes):
        return np.zeros((0, 7))
    m, k = lanes.shape[:2]
    cand = 4 * want
    li, t = rng.integers(0, m, cand), rng.uniform(0, k - 1.001, cand)
    j = np.floor(t).astype(int)
    f = (t - j)[:, None]
    p = lanes[li, j] * (1 - f) + lanes[li, j + 1] * f
    d = lanes[li, j + 1] - lanes[li, j]
    ok = np.hypot(p[:, 0] - 1.3, p[:, 1]) > cfg.ego_clearance
    keep: list[int] = []
    for i in np.flatnonzero(ok):  # greedy spacing over <= 4 x `vehicles` candidates
        if all(np.hypot(*(p[i] - p[q])) > 7.0 for q in keep):
            keep.append(int(i))
        if len(keep) == want:
            break
    keep_a = np.array(keep, np.int64)
    n = len(keep_a)
    size = np.stack([rng.uniform(4.0, 4.9, n), rng.uniform(1.75, 2.0, n), rng.uniform(1.4, 1.8, n)], axis=1)
    return np.column_stack([p[keep_a], np.arctan2(d[keep_a, 1], d[keep_a, 0]), size, rng.uniform(0.15, 0.9, n)])


@dataclass
class VehicleViews:
    """The vehicles of a frame as every camera sees them (`vehicle_views`)."""

    pixels: np.ndarray  # (S, V, 8, 2) int32 fixed-point corner pixels
    drawn: np.ndarray  # (S, V, 6) faces turned to the camera with every corner in front of it
    order: np.ndarray  # (S, V) vehicles far to near
    shade: np.ndarray  # (V, 6, 3) face colours


def vehicle_views(vehicles: np.ndarray, colours: np.ndarray, rig: CameraRig) -> VehicleViews:
    """Project the vehicle boxes (`place_vehicles`) into every camera at once."""
    v = len(vehicles)
    c, s = np.cos(vehicles[:, 2]), np.sin(vehicles[:, 2])
    rot = np.zeros((v, 3, 3))
    rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1], rot[:, 2, 2] = c, -s, s, c, 1.0
    local = _CORNERS[None] * vehicles[:, None, 3:6]  # (V, 8, 3)
    base = np.column_stack([vehicles[:, :2], np.full(v, rig.ground_z)])
    corners = np.einsum("vij,vkj->vki", rot, local) + base[:, None]  # (V, 8, 3) ego
    e2c = rig.ego_to_cam
    cam = np.einsum("sij,vkj->svki", e2c[:, :3, :3], corners) + e2c[:, None, None, :3, 3]  # (S, V, 8, 3)
    pos = rig.cam_to_ego[:, :3, 3]  # (S, 3)
    normals = np.einsum("vij,fj->vfi", rot, _FACE_NORMALS)  # (V, 6, 3)
    centres = corners[:, _FACES].mean(axis=2)  # (V, 6, 3)
    facing = np.einsum("vfi,svfi->svf", normals, centres[None] - pos[:, None, None]) < 0
    front = (cam[..., 2] > rig.near)[:, :, _FACES].all(axis=3)  # (S, V, 6)
    k = rig.intrinsics
    uv = cam[..., :2] / np.maximum(cam[..., 2:], rig.near) * np.stack([k[:, 0, 0], k[:, 1, 1]], -1)[:, None, None]
    uv = uv + k[:, None, None, :2, 2]
    light = np.clip(normals @ np.array([0.3, 0.2, 0.93]), 0, 1) * 0.5 + 0.45  # (V, 6)
    dist = np.linalg.norm(vehicles[None, :, :2] - pos[:, None, :2], axis=2)
    return VehicleViews(
        pixels=np.round(uv * _ONE).astype(np.int32),
        drawn=facing & front,
        order=np.argsort(-dist, axis=1),
        shade=colours[:, None, :] * light[..., None],
    )


def _draw_vehicles(img: np.ndarray, views: VehicleViews, cam: int, gain: np.ndarray | float = 1.0) -> None:
    """Paint the boxes into camera `cam`'s image, far to near (the nearer hide the farther and the road)."""
    if not views.drawn[cam].any():
        return
    shade = np.clip(views.shade * gain, 0, 255).tolist()  # (V, 6, 3) Python floats for cv2
    for v in views.order[cam]:  # a handful of vehicles, <= 3 faces each
        for f in np.flatnonzero(views.drawn[cam, v]):
            cv2.fillConvexPoly(img, views.pixels[cam, v, _FACES[f]], shade[v][f], cv2.LINE_AA, _SHIFT)


# ------------------------------------------------------------------------------------------ frames
def render_frame(
    scene: RoadScene,
    rig: CameraRig,
    cfg: RenderConfig | None = None,
    seed: int | np.random.Generator = 0,
    pad_to: int = 32,
    marks: Marks | None = None,
) -> np.ndarray:
    """Every camera's image of `scene`: (S, H, W, 3) uint8 RGB, each view at the top left of a canvas of
    `rig.padded_hw(pad_to)` (K unchanged), zeros elsewhere. Deterministic for an int seed. `marks`: the
    scene's `infer_marks`, when the caller has them already."""
    cfg = cfg or RenderConfig()
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    palette = Palette.draw(rng)
    tex = draw_texture(scene, cfg, rng, palette, marks)
    vehicles = place_vehicles(scene, cfg, rng)
    colours = rng.uniform(20, 230, (len(vehicles), 3))
    views = vehicle_views(vehicles, colours, rig)
    hp, wp = rig.padded_hw(pad_to)
    out = np.zeros((rig.num_cameras, hp, wp, 3), np.uint8)
    homs = ground_homography(rig, cfg)
    lines = horizon(rig)
    gain = (1 + rng.uniform(-cfg.brightness, cfg.brightness)) * (
        1 + rng.uniform(-cfg.exposure, cfg.exposure, rig.num_cameras)
    )
    balance = 1 + rng.uniform(-cfg.white_balance, cfg.white_balance, 3)
    table = palette.table()
    for i in range(rig.num_cameras):  # one warp per camera
        h, w = (int(x) for x in rig.hw[i])
        grey = cv2.warpPerspective(
            tex, homs[i], (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=OFFROAD
        )
        view = out[i, :h, :w]  # drawn straight into the padded canvas
        scale = gain[i] * balance  # this camera's photometric change, folded into every colour
        cv2.LUT(cv2.cvtColor(grey, cv2.COLOR_GRAY2RGB), palette.lut(scale, table), dst=view)
        sky = _half_plane_polygon(lines[i], h, w)
        if sky is not None:
            colour = tuple(float(x) for x in np.clip(palette.sky * scale, 0, 255))
            cv2.fillPoly(view, [np.round(sky * _ONE).astype(np.int32)], colour, cv2.LINE_AA, _SHIFT)
        _draw_vehicles(view, views, i, scale)
    return out
