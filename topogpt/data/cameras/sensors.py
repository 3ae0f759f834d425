"""Camera data for map-only sources: a rendered rig per scene, moved with the global augmentation.

A rendered rig is just another sensor: `SensorConfig` names a preset rig (`topogpt.data.cameras.rig`), its
scale, per-frame calibration jitter and the rendering options; `CameraRenderer` renders every scene of a
batch through its own jittered rig (`topogpt.data.cameras.render.render_frame`, before augmentation: the images
show the scene as the car sees it) and `move_rigs` applies the batch's global augmentation to the rigs,
so that one transform moves lanes, raster and cameras together and GT lanes projected with the moved
rig land on the rendered markings:

- rotation / translation T (ego frame): cam_to_ego' = T cam_to_ego; images and K unchanged;
- mirror (y -> -y): a reflection is not a camera pose, so the image is flipped left-right instead
  and the camera's x axis with it: cam_to_ego' = T M cam_to_ego F (M = diag(1, -1, 1), F = diag(-1, 1, 1)
  in camera axes, a proper rotation again) and cx' = W - 1 - cx. Camera names keep their slots.

The same moves apply to real camera data (a rig read from OpenLane-V2 frames), which cannot be re-rendered.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from topogpt.data.cameras.render import RenderConfig, RoadScene, render_frame
from topogpt.data.cameras.rig import RIGS, CameraRig, camera_rig, front_crop_rows
from topogpt.data.maps.shards import record_boundaries, record_to_graph
from topogpt.data.scene.bev import BEVGrid
from topogpt.data.scene.lane_graph import LaneGraph


@dataclass(frozen=True)
class SensorConfig:
    """Rendered cameras of a map-only DataModule.

    Args:
        rig: a preset of `topogpt.data.cameras.rig.RIGS` (`openlanev2_A`: 7 cameras, `openlanev2_B`: 6).
        scale: image scale of the preset (1/8: 1550 x 2048 -> 194 x 256 on subset A).
        jitter: per-frame calibration jitter (CameraRig.jittered defaults) on training and validation.
        pad_to: every view is padded (bottom / right) to a common size, a multiple of this.
        crop_front: cut subset A's portrait front camera to TopoNet's rows 356:1906 (of 2048), as the
            OpenLane-V2 image pipeline does, so rendered and real batches have one shape.
        render: rendering options (`topogpt.data.cameras.render.RenderConfig`); its `bev` is set to the DataModule's.
    """

    rig: str = "openlanev2_A"
    scale: float = 0.125
    jitter: bool = True
    pad_to: int = 32
    crop_front: bool = True
    render: RenderConfig = field(default_factory=RenderConfig)

    def __post_init__(self) -> None:
        if self.rig not in RIGS:
            raise ValueError(f"SensorConfig: unknown rig {self.rig!r} (choose from {sorted(RIGS)})")
        if not self.scale > 0 or self.pad_to < 1:
            raise ValueError(f"SensorConfig: scale must be > 0 and pad_to >= 1, got {self.scale}, {self.pad_to}")


class CameraRenderer:
    """Renders the cameras of a batch of scenes (see the module docstring).

    Args:
        cfg: the sensor settings.
        bev: the DataModule's box (the ground texture covers it).
    """

    def __init__(self, cfg: SensorConfig, bev: BEVGrid) -> None:
        self.cfg = cfg
        rig = camera_rig(cfg.rig, cfg.scale)
        if cfg.crop_front and rig.hw[0, 0] > rig.hw[0, 1]:  # subset A's portrait front camera
            rig = rig.cropped(0, *front_crop_rows(int(rig.hw[0, 0])))
        self.rig = rig
        self.render_cfg = replace(cfg.render, bev=bev)

    @property
    def image_hw(self) -> tuple[int, int]:
        """(H, W) of every padded view."""
        return self.rig.padded_hw(self.cfg.pad_to)

    def __call__(
        self, graphs: list[LaneGraph], rng: np.random.Generator, bounds: list[list | None] | None = None
    ) -> dict[str, np.ndarray]:
        """B scenes -> `images` (B, S, H, W, 3) uint8 RGB, `intrinsics` (B, S, 3, 3), `cam_to_ego` (B, S, 4, 4),
        `hw` (B, S, 2) each view's size inside its padded canvas. `bounds`: per scene its lane boundaries
        (`record_bounds`), None where a scene has none (the centerlines are offset instead)."""
        b, s = len(graphs), self.rig.num_cameras
        h, w = self.image_hw
        images = np.zeros((b, s, h, w, 3), np.uint8)
        k = np.zeros((b, s, 3, 3))
        c2e = np.zeros((b, s, 4, 4))
        seeds = rng.integers(0, 2**63 - 1, (b, 2))
        for i, g in enumerate(graphs):  # one rendered rig per scene
            rig = self.rig.jittered(int(seeds[i, 0])) if self.cfg.jitter else self.rig
            scene = RoadScene(g.lanes, g.edges, bounds=None if bounds is None else bounds[i])
            images[i] = render_frame(scene, rig, self.render_cfg, int(seeds[i, 1]), self.cfg.pad_to)
            k[i], c2e[i] = rig.intrinsics, rig.cam_to_ego
        return {"images": images, "intrinsics": k, "cam_to_ego": c2e, "hw": np.broadcast_to(self.rig.hw, (b, s, 2))}


def move_rigs(
    sensors: dict[str, np.ndarray],
    mirror: np.ndarray,
    theta: np.ndarray,
    shift: np.ndarray,
    channels_first: bool = False,
) -> dict[str, Any]:
    """Apply per-scene global augmentations (mirror (B,), theta (B,) radians, shift (B, 2) metres, as
    `GlobalAugment.sample` draws them) to the rigs and images of `CameraRenderer` output (module docstring);
    images (B, S, H, W, 3), or (B, S, 3, H, W) with `channels_first`."""
    images, k, c2e, hw = (sensors[key] for key in ("images", "intrinsics", "cam_to_ego", "hw"))
    b = len(mirror)
    c, s = np.cos(theta), np.sin(theta)
    t = np.zeros((b, 4, 4))
    t[:, 0, 0], t[:, 0, 1], t[:, 1, 0], t[:, 1, 1] = c, -s, s, c
    t[:, 2, 2] = t[:, 3, 3] = 1.0
    t[:, :2, 3] = shift
    m = np.where(mirror, -1.0, 1.0)
    t[:, :, 1] *= m[:, None]  # T M: mirror first (y -> -y), then rotate and translate
    flip = np.tile(np.eye(4), (b, 1, 1))
    flip[:, 0, 0] = m  # F: the camera x axis turns with the image
    c2e = np.einsum("bij,bsjk,bkl->bsil", t, c2e, flip)
    k = k.copy()
    if mirror.any():
        images = images.copy()
        w = hw[..., 1]
        k[mirror, :, 0, 2] = (w[mirror] - 1) - k[mirror, :, 0, 2]
        for i in np.flatnonzero(mirror):  # flip each view inside its own width (padding stays right)
            for j in range(images.shape[1]):
                hh, ww = (int(x) for x in hw[i, j])
                if channels_first:
                    images[i, j, :, :hh, :ww] = images[i, j, :, :hh, :ww][..., ::-1]
                else:
                    images[i, j, :hh, :ww] = images[i, j, :hh, :ww][:, ::-1]
    return {"images": images, "intrinsics": k, "cam_to_ego": c2e, "hw": hw}


def rig_of(sensors: dict[str, np.ndarray], i: int, names: tuple[str, ...], ground_z: float = 0.0) -> CameraRig:
    """The (moved) rig of scene `i` of a batch's sensor arrays, as a CameraRig (tests, pictures)."""
    return CameraRig(
        names, np.asarray(sensors["hw"][i]), sensors["intrinsics"][i], sensors["cam_to_ego"][i], ground_z=ground_z
    )


def record_bounds(rec: dict[str, Any]) -> list[tuple[np.ndarray, str, int, str]] | None:
    """A shard record's lane boundaries as `RoadScene.bounds` (points, side, lane index, mark type); None when
    the record has none (prepared without `scene.with_boundaries`)."""
    if "left_points" not in rec:
        return None
    index = {int(i): n for n, i in reversed(list(enumerate(np.asarray(rec["ids"]).tolist())))}  # first lane per id
    return [
        (np.asarray(pts, np.float64), side, index.get(lane_id, -1), mark)
        for side in ("left", "right")
        for lane_id, mark, pts in record_boundaries(rec, side)
        if len(pts) >= 2
    ]


def graph_and_bounds(rec: dict[str, Any]) -> tuple[LaneGraph, list | None]:
    """A shard record -> (its LaneGraph, its boundaries): what a DataModule with cameras reads."""
    return record_to_graph(rec), record_bounds(rec)
