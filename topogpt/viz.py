"""Pictures of lane graphs in their BEV box (OpenCV, RGB uint8): for validation images, tools and notebooks.

Every drawing takes the `BEVGrid` (`topogpt.data.scene.bev`) whose box it shows, with y up (left of the ego at the
top), x to the right; the picture has the raster's size unless `size` says otherwise.
"""

from __future__ import annotations

import cv2
import numpy as np

from topogpt.data.cameras.rig import CameraRig
from topogpt.data.scene.bev import PAPER_BEV, BEVGrid
from topogpt.data.scene.lane_graph import LaneGraph
from topogpt.data.scene.raster import occupancy


def draw_lane_graph(
    graph: LaneGraph,
    bev: BEVGrid = PAPER_BEV,
    color: tuple[int, int, int] = (255, 255, 255),
    canvas: np.ndarray | None = None,
    size: tuple[int, int] | None = None,
) -> np.ndarray:
    """Draw lanes as polylines with a dot at each start, on an (H, W, 3) uint8 RGB image (y up).

    Args:
        graph: the lanes, metres in the box of `bev`.
        bev: the box drawn.
        color: RGB.
        canvas: draw onto this (H, W, 3) image (its size wins); else a black one.
        size: (H, W) of a new image; default: the raster size of `bev`.
    """
    h, w = canvas.shape[:2] if canvas is not None else (size or bev.raster_size)
    img = np.zeros((h, w, 3), np.uint8) if canvas is None else canvas
    if graph.num_lanes:
        (x0, x1), (y0, y1) = bev.x_range, bev.y_range
        xy = graph.lanes.astype(np.float64)  # a picture of any size: the box spans it edge to edge, y up
        col = (xy[..., 0] - x0) / (x1 - x0) * w
        row = (1.0 - (xy[..., 1] - y0) / (y1 - y0)) * h  # y up in the picture
        pts = np.round(np.stack([col, row], axis=-1)).astype(np.int32)  # (M, K, 2)
        cv2.polylines(img, list(pts), False, color, 1, cv2.LINE_AA)
        for p in pts[:, 0]:
            cv2.circle(img, (int(p[0]), int(p[1])), 2, color, -1)
    return img


def _to_pixels(xy: np.ndarray, bev: BEVGrid, h: int, w: int) -> np.ndarray:
    """(..., 2) metres in the box of `bev` -> (..., 2) float pixel (col, row) on an (h, w) picture, y up."""
    (x0, x1), (y0, y1) = bev.x_range, bev.y_range
    xy = np.asarray(xy, np.float64)
    return np.stack([(xy[..., 0] - x0) / (x1 - x0) * w, (1.0 - (xy[..., 1] - y0) / (y1 - y0)) * h], axis=-1)


def joint_arrows(lanes: np.ndarray, edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(M, K, C) lanes and (E, 2) edges -> (E, C) tails and (E, C) heads of an arrow across each edge's joint: from
    2 points before the predecessor's end to 2 points after the successor's start."""
    e = np.asarray(edges, np.int64).reshape(-1, 2)
    k = lanes.shape[1] if len(lanes) else 1
    return lanes[e[:, 0], max(0, k - 3)], lanes[e[:, 1], min(2, k - 1)]


def draw_topology(
    pred: LaneGraph,
    gt: LaneGraph | None = None,
    bev: BEVGrid = PAPER_BEV,
    size: tuple[int, int] | None = None,
    eps: float = 0.5,
    color: tuple[int, int, int] = (255, 80, 80),
) -> np.ndarray:
    """A lane graph with its edges, against its GT: (H, W, 3) uint8 RGB, y up.

    GT lanes grey, generated lanes in `color` (red) with a dot at each start; every generated edge i -> j is a green
    arrow across the joint (from a little before the end of i to a little after the start of j). With `gt`, each GT
    edge whose two lanes are both matched but whose generated lanes do not connect (`topogpt.metrics.connections`)
    is marked by a yellow segment over the gap and a yellow cross at its middle, and each GT edge with a lane
    unmatched by a hollow blue circle at the GT joint.

    Args:
        pred: the generated (or predicted) graph.
        gt: its ground truth (None: the graph and its edges only).
        bev: the box drawn.
        size: (H, W); default 4x the raster of `bev`.
        eps: the endpoint rule, metres.
        color: RGB of `pred`'s lanes (a GT graph drawn alone: pass a neutral one).
    """
    from topogpt.metrics.connections import edge_status

    h, w = size or (4 * bev.raster_size[0], 4 * bev.raster_size[1])
    img = np.zeros((h, w, 3), np.uint8)
    if gt is not None:
        draw_lane_graph(gt, bev, (110, 110, 110), canvas=img)
    draw_lane_graph(pred, bev, color, canvas=img)
    r = max(3, h // 80)
    tails, heads = (np.round(_to_pixels(x, bev, h, w)).astype(int) for x in joint_arrows(pred.lanes, pred.edges))
    for a, b in zip(tails, heads, strict=True):
        cv2.arrowedLine(img, tuple(a), tuple(b), (60, 230, 60), 2, cv2.LINE_AA, tipLength=0.45)
    if gt is not None and gt.num_lanes:
        status, ends = edge_status(pred, gt, eps)
        e = np.asarray(gt.edges, np.int64).reshape(-1, 2)
        for k in np.flatnonzero(status == 1):
            a, b = (tuple(np.round(_to_pixels(x, bev, h, w)).astype(int)) for x in ends[k])
            cv2.line(img, a, b, (255, 230, 0), 2, cv2.LINE_AA)
            m = np.round(_to_pixels(ends[k].mean(0), bev, h, w)).astype(int)
            cv2.drawMarker(img, (int(m[0]), int(m[1])), (255, 230, 0), cv2.MARKER_TILTED_CROSS, 2 * r + 4, 2)
        for k in np.flatnonzero(status == 2):
            c = np.round(_to_pixels(gt.lanes[e[k, 0], -1], bev, h, w)).astype(int)
            cv2.circle(img, (int(c[0]), int(c[1])), r + 2, (80, 160, 255), 1, cv2.LINE_AA)
    return img


def render_comparison(raster: np.ndarray, gt: LaneGraph, pred: LaneGraph, bev: BEVGrid = PAPER_BEV) -> np.ndarray:
    """One row [raster occupancy | GT (green) | generated (red) | overlay] as (H, 4 W + 3, 3) uint8.

    Args:
        raster: (2, Y, X) direction raster of the scene, drawn in the box of `bev`.
        gt: ground-truth lanes.
        pred: generated lanes.
        bev: the box of the raster and the lanes.
    """
    occ = occupancy(raster)[::-1]  # (Y, X), flipped so y points up like the drawings
    h, w = occ.shape
    ras = np.repeat((occ * 200).astype(np.uint8)[..., None], 3, axis=2)
    g = draw_lane_graph(gt, bev, (0, 220, 0), size=(h, w))
    p = draw_lane_graph(pred, bev, (255, 60, 60), size=(h, w))
    both = draw_lane_graph(pred, bev, (255, 60, 60), canvas=g.copy())
    sep = np.full((h, 1, 3), 128, np.uint8)
    return np.concatenate([ras, sep, g, sep, p, sep, both], axis=1)


def raster_to_rgb(raster: np.ndarray) -> np.ndarray:
    """(2, Y, X) direction raster -> (Y, X, 3) uint8 RGB, y up: hue = the lanes' direction, black = no lane."""
    hue = (np.degrees(np.arctan2(raster[1], raster[0])) % 360 / 2).astype(np.uint8)
    value = occupancy(raster).astype(np.uint8) * 255
    hsv = np.stack([hue, np.full_like(hue, 255), value], axis=-1)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[::-1]


def projected_segments(rig: CameraRig, cam: int, graph: LaneGraph) -> np.ndarray:
    """(P, 2, 2) pixel segments of `graph`'s lanes in camera `cam`, both ends in front of it (z from the graph, else
    the rig's road plane)."""
    if not graph.num_lanes:
        return np.zeros((0, 2, 2))
    m, k = graph.lanes.shape[:2]
    z = graph.z if graph.z is not None else np.full((m, k), rig.ground_z)
    pts = np.concatenate([graph.lanes.astype(np.float64), np.asarray(z, np.float64)[..., None]], axis=-1)
    px, depth, _ = rig.project(pts.reshape(-1, 3))
    uv, front = px[cam].reshape(m, k, 2), (depth[cam] > rig.near).reshape(m, k)
    ok = front[:, :-1] & front[:, 1:]
    return np.stack([uv[:, :-1][ok], uv[:, 1:][ok]], axis=1)


def draw_projected_lanes(
    image: np.ndarray, rig: CameraRig, cam: int, graph: LaneGraph, color: tuple[int, int, int] = (0, 255, 0)
) -> np.ndarray:
    """GT lanes (on the road plane, or at their `z`) projected into camera `cam`'s (H, W, 3) image, in place.
    Segments with an end behind the camera are left out."""
    seg = projected_segments(rig, cam, graph)  # (P, 2, 2)
    if len(seg):
        cv2.polylines(image, list(np.round(seg * 16).astype(np.int32)), False, color, 1, cv2.LINE_AA, 4)
    return image


def camera_mosaic(
    images: np.ndarray,
    rig: CameraRig,
    graph: LaneGraph | None = None,
    raster: np.ndarray | None = None,
    bev: BEVGrid = PAPER_BEV,
) -> np.ndarray:
    """A frame's cameras on a 3 x 3 grid by where they look (front row, sides, rear row; left on the left) with
    the GT lanes projected (green) and the BEV raster plus lanes in the middle: (3 H, 3 W, 3) uint8 RGB.

    Args:
        images: (S, 3, H, W) or (S, H, W, 3) uint8 views, each at the top left of its canvas (`rig.hw`).
        rig: the frame's cameras.
        graph: GT lanes in the ego frame (None: none drawn).
        raster: (2, Y, X) direction raster of the scene for the middle cell (None: lanes on black).
        bev: the box of the raster.
    """
    imgs = np.asarray(images)
    if imgs.shape[1] == 3 and imgs.shape[-1] != 3:
        imgs = imgs.transpose(0, 2, 3, 1)
    s, h, w = imgs.shape[:3]
    fwd = rig.cam_to_ego[:, :3, 2]
    yaw = np.degrees(np.arctan2(fwd[:, 1], fwd[:, 0]))
    row = np.where(np.abs(yaw) < 60, 0, np.where(np.abs(yaw) < 125, 1, 2))
    left = np.where(yaw > 0, 0, 2)  # left of the picture = left of the car
    front_col = np.where(np.abs(yaw) <= 15, 1, left)
    rear_col = np.where(np.abs(np.abs(yaw) - 180) < 15, 1, left)
    col = np.where(row == 0, front_col, np.where(row == 1, left, rear_col))
    out = np.zeros((3 * h, 3 * w, 3), np.uint8)
    for i in range(s):
        view = np.ascontiguousarray(imgs[i])
        hh, ww = (int(x) for x in rig.hw[i])
        if graph is not None:
            draw_projected_lanes(view[:hh, :ww], rig, i, graph)
        cv2.putText(view, rig.names[i], (3, 11), cv2.FONT_HERSHEY_SIMPLEX, 0.32, (255, 255, 0), 1, cv2.LINE_AA)
        r, c = int(row[i]), int(col[i])
        out[r * h : (r + 1) * h, c * w : (c + 1) * w] = view
    mid = raster_to_rgb(raster) if raster is not None else np.zeros((*bev.raster_size, 3), np.uint8)
    if graph is not None:
        mid = draw_lane_graph(graph, bev, (0, 255, 0), canvas=mid.copy())
    scale = min(h / mid.shape[0], w / mid.shape[1])
    mid = cv2.resize(mid, (int(mid.shape[1] * scale), int(mid.shape[0] * scale)), interpolation=cv2.INTER_AREA)
    oy, ox = h + (h - mid.shape[0]) // 2, w + (w - mid.shape[1]) // 2
    out[oy : oy + mid.shape[0], ox : ox + mid.shape[1]] = mid
    return out


def show(image: np.ndarray) -> np.ndarray:
    """Display an (H, W, 3) RGB uint8 image inline when running in a notebook (IPython); return it either way."""
    try:
        from IPython import get_ipython
        from IPython.display import Image, display
    except ImportError:
        return image
    if get_ipython() is not None:
        display(Image(data=cv2.imencode(".png", np.ascontiguousarray(image[..., ::-1]))[1].tobytes()))
    return image
