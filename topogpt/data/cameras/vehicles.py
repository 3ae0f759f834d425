"""Simple 3-D vehicles of a rendered frame: boxes standing on lane points (`place_vehicles`), projected
into every camera (`vehicle_views`) and painted far to near, so that they hide the road behind them."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from topogpt.data.cameras.rig import CameraRig
from topogpt.data.cameras.road import _ONE, _SHIFT, RenderConfig, RoadScene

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
