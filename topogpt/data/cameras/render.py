"""Camera images rendered from a lane-graph scene: a ground texture in the ego frame, warped into every camera.

A scene (`RoadScene`: lane centerlines, their successor edges and, where the source has them, the lane
boundaries with mark types) is drawn once as a top-down ground texture over the BEV box (`GroundTexture`,
`res` metres per texel, texel (row, col) centred on y0 + (row + 0.5) res, x0 + (col + 0.5) res, as the
scene raster lays out y and x): off-road ground, the road surface (every lane's centerline swept to
the lane width), lane markings and stop lines, each with noise. Every camera then sees the road plane
through one homography (`ground_homography`, cv2.warpPerspective), the sky above its horizon line,
simple 3-D vehicles standing on lanes (painted far to near, so they hide the road behind them) and
per-frame photometric variety. Everything random comes from one seed.

Lane markings (the source's mark types, else inferred from the lane areas; stop lines) come from
`topogpt.data.cameras.marks`, the vehicles from `topogpt.data.cameras.vehicles`, the scene, the settings
and the texture's frame from `topogpt.data.cameras.road`; this module re-exports their names.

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

from topogpt.data.cameras.marks import (  # noqa: F401 (re-exported)
    CENTRE,
    DASHED,
    MARK_TYPES,
    NONE,
    SOLID,
    UNKNOWN,
    Marks,
    _stack_bounds,
    infer_marks,
    lane_areas,
    lane_polygons,
    mark_class,
    stop_lines,
    tangents_flat,
)
from topogpt.data.cameras.rig import CameraRig
from topogpt.data.cameras.road import (  # noqa: F401 (re-exported)
    _ONE,
    _SHIFT,
    RenderConfig,
    RoadScene,
    _fixed,
    texel_to_ground,
    to_texels,
)
from topogpt.data.cameras.vehicles import (  # noqa: F401 (re-exported)
    VehicleViews,
    _draw_vehicles,
    place_vehicles,
    vehicle_views,
)
from topogpt.data.scene.geometry import resample_flat  # noqa: F401 (re-exported)


# ----------------------------------------------------------------------------------------- geometry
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
