"""Multi-view camera rigs: pinhole cameras around the ego, projection onto images and back onto the road.

Frames and conventions (OpenLane-V2's, docs/design.md):
- Ego frame: x forward, y left, z up, metres. The road is the plane z = `ground_z` (subset A keeps the
  Argoverse 2 ego origin at the rear axle, about 0.33 m above the road: `ground_z` = -0.33; subset B's
  nuScenes origin lies on the road: 0).
- Camera frame: OpenCV axes, x right, y down, z forward (the optical axis); depth = camera z.
- `cam_to_ego` (S, 4, 4) maps camera coordinates to the ego frame. This is what OpenLane-V2 calls a
  camera's `extrinsic` (camera -> ego, the opposite of the textbook meaning): p_ego = R p_cam + t.
- `intrinsics` (S, 3, 3): pinhole K (fx = fy, no skew); pixel (u, v) = column, row of the pixel centre
  grid, u = fx x / z + cx. Images are never undistorted (as the devkit, TopoNet and TopoMLP do).
- `hw` (S, 2): each camera's image height and width in pixels (subset A's front camera is portrait).

Presets `openlanev2_A` / `openlanev2_B` are the real calibrations of one Argoverse 2 log and of nuScenes
log n015 (K, image size, yaw, pitch, position), scaled by `scale` (the image size rounded, K scaled
exactly, as a resize by that factor does). Real data reads K and the extrinsics per frame
(`CameraRig.from_openlanev2`), never these numbers.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

Seed = int | np.random.Generator | None


def look_rotation(yaw_deg: np.ndarray, pitch_down_deg: np.ndarray) -> np.ndarray:
    """(S, 3, 3) camera -> ego rotations of level cameras (no roll) looking at a yaw and a downward pitch.

    Yaw: heading of the optical axis, counter-clockwise from ego +x (left positive). The columns are
    the camera axes in the ego frame: x right, y down, z forward (OpenCV).
    """
    yaw, pitch = np.radians(np.asarray(yaw_deg, np.float64)), np.radians(np.asarray(pitch_down_deg, np.float64))
    fwd = np.stack([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), -np.sin(pitch)], axis=-1)
    right = np.stack([np.sin(yaw), -np.cos(yaw), np.zeros_like(yaw)], axis=-1)
    down = np.cross(fwd, right)
    return np.stack([right, down, fwd], axis=-1)


def rigid(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """(..., 4, 4) homogeneous transforms from (..., 3, 3) rotations and (..., 3) translations."""
    rotation, translation = np.asarray(rotation, np.float64), np.asarray(translation, np.float64)
    out = np.zeros((*rotation.shape[:-2], 4, 4))
    out[..., :3, :3] = rotation
    out[..., :3, 3] = translation
    out[..., 3, 3] = 1.0
    return out


def invert_rigid(transform: np.ndarray) -> np.ndarray:
    """(..., 4, 4) inverses of rigid transforms: [R^T | -R^T t]."""
    r = np.swapaxes(transform[..., :3, :3], -1, -2)
    return rigid(r, -np.einsum("...ij,...j->...i", r, transform[..., :3, 3]))


def _rng(seed: Seed) -> np.random.Generator:
    return seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)


@dataclass(frozen=True)
class CameraRig:
    """S pinhole cameras on the ego vehicle (see the module docstring for frames and units).

    Args:
        names: (S,) camera names, unique, in the data's order (OpenLane-V2: the front camera first).
        hw: (S, 2) image height, width, pixels.
        intrinsics: (S, 3, 3) K.
        cam_to_ego: (S, 4, 4) camera -> ego transforms (OpenLane-V2's `extrinsic`).
        ground_z: height of the road plane in the ego frame, metres.
        near: points closer than this in depth (metres) are not visible.
        name: where the rig comes from (a preset, a frame file); errors name it.

    Raises:
        ValueError: naming the camera and field, for shapes, non-finite values, focal lengths <= 0,
            rotations that are not proper rotations, or image sizes < 1.
    """

    names: tuple[str, ...]
    hw: np.ndarray
    intrinsics: np.ndarray
    cam_to_ego: np.ndarray
    ground_z: float = 0.0
    near: float = 0.1
    name: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        where = f"CameraRig {self.name!r}" if self.name else "CameraRig"
        names = tuple(str(n) for n in self.names)
        s = len(names)
        if s == 0:
            raise ValueError(f"{where}: no cameras")
        if len(set(names)) != s:
            raise ValueError(f"{where}: camera names repeat: {names}")
        arrays = {
            "hw": (np.asarray(self.hw, np.int64), (s, 2)),
            "intrinsics": (np.asarray(self.intrinsics, np.float64), (s, 3, 3)),
            "cam_to_ego": (np.asarray(self.cam_to_ego, np.float64), (s, 4, 4)),
        }
        for key, (arr, shape) in arrays.items():
            if arr.shape != shape:
                raise ValueError(f"{where}: {key} has shape {arr.shape}, expected {shape} for {s} cameras")
            bad = ~np.isfinite(arr.reshape(s, -1)).all(axis=1)
            if bad.any():
                raise ValueError(f"{where}: camera {names[int(np.argmax(bad))]!r}: {key} is not finite")
        hw, k, c2e = (a for a, _ in arrays.values())
        checks = [
            ((hw < 1).any(axis=1), "hw: image height and width must be >= 1"),
            ((k[:, 0, 0] <= 0) | (k[:, 1, 1] <= 0), "intrinsics: focal lengths must be > 0"),
            (np.abs(k[:, 2] - [0.0, 0.0, 1.0]).max(axis=1) > 1e-9, "intrinsics: last row must be [0, 0, 1]"),
            (np.abs(c2e[:, 3] - [0.0, 0.0, 0.0, 1.0]).max(axis=1) > 1e-9, "cam_to_ego: last row must be [0, 0, 0, 1]"),
        ]
        r = c2e[:, :3, :3]
        ortho = np.abs(np.einsum("sji,sjk->sik", r, r) - np.eye(3)).max(axis=(1, 2))
        checks.append(((ortho > 1e-5) | (np.linalg.det(r) < 0), "cam_to_ego: rotation is not a proper rotation"))
        for bad, msg in checks:
            if bad.any():
                raise ValueError(f"{where}: camera {names[int(np.argmax(bad))]!r}: {msg}")
        if not (np.isfinite(self.ground_z) and np.isfinite(self.near) and self.near > 0):
            raise ValueError(f"{where}: ground_z must be finite and near > 0, got {self.ground_z}, {self.near}")
        for key, value in (("names", names), ("hw", hw), ("intrinsics", k), ("cam_to_ego", c2e)):
            if isinstance(value, np.ndarray):
                value.setflags(write=False)
            object.__setattr__(self, key, value)
        object.__setattr__(self, "ground_z", float(self.ground_z))
        object.__setattr__(self, "near", float(self.near))

    # ------------------------------------------------------------------------------------ matrices
    @property
    def num_cameras(self) -> int:
        """S."""
        return len(self.names)

    @property
    def ego_to_cam(self) -> np.ndarray:
        """(S, 4, 4) ego -> camera transforms."""
        return invert_rigid(self.cam_to_ego)

    @property
    def ego_to_pixel(self) -> np.ndarray:
        """(S, 3, 4) K [R^T | -R^T t]: homogeneous ego points -> (u w, v w, w), w = depth."""
        return np.einsum("sij,sjk->sik", self.intrinsics, self.ego_to_cam[:, :3, :])

    # --------------------------------------------------------------------------------- projection
    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ego points into every camera.

        Args:
            points: (N, 3) ego-frame points, metres.

        Returns:
            pixels (S, N, 2) (u, v), NaN where depth <= `near`; depth (S, N) metres along the optical
            axis; visible (S, N): depth > `near` and the pixel inside the image (0 <= u < W, 0 <= v < H).
        """
        pts = np.asarray(points, np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"CameraRig.project: points must be (N, 3), got {pts.shape}")
        p = self.ego_to_pixel  # (S, 3, 4)
        uvw = np.einsum("sij,nj->sni", p[:, :, :3], pts) + p[:, None, :, 3]  # (S, N, 3)
        depth = uvw[..., 2]
        front = depth > self.near
        with np.errstate(divide="ignore", invalid="ignore"):
            pixels = np.where(front[..., None], uvw[..., :2] / depth[..., None], np.nan)
        h, w = self.hw[:, 0, None], self.hw[:, 1, None]
        u, v = pixels[..., 0], pixels[..., 1]
        visible = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        return pixels, depth, visible

    def unproject_ground(self, pixels: np.ndarray, z: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Pixels of every camera back onto the road plane (the inverse of `project` for road points).

        Args:
            pixels: (S, N, 2) (u, v) per camera.
            z: height of the plane, ego frame; None: `ground_z`.

        Returns:
            points (S, N, 3) ego frame (NaN where invalid); valid (S, N): the pixel's ray meets the
            plane in front of the camera.
        """
        px = np.asarray(pixels, np.float64)
        if px.ndim != 3 or px.shape[0] != self.num_cameras or px.shape[2] != 2:
            raise ValueError(f"CameraRig.unproject_ground: pixels must be ({self.num_cameras}, N, 2), got {px.shape}")
        z = self.ground_z if z is None else float(z)
        homog = np.concatenate([px, np.ones((*px.shape[:2], 1))], axis=-1)
        rays = np.einsum("sij,snj->sni", np.linalg.inv(self.intrinsics), homog)  # camera frame, z = 1
        dirs = np.einsum("sij,snj->sni", self.cam_to_ego[:, :3, :3], rays)  # ego frame
        origin = self.cam_to_ego[:, None, :3, 3]  # (S, 1, 3)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (z - origin[..., 2]) / dirs[..., 2]  # ray parameter = depth (rays have camera z = 1)
        valid = np.isfinite(s) & (s > self.near)
        points = np.where(valid[..., None], origin + s[..., None] * dirs, np.nan)
        return points, valid

    # ------------------------------------------------------------------------------- image changes
    def scaled(self, scale: float) -> CameraRig:
        """Every image resized by one factor: K's first two rows times `scale`, sizes rounded."""
        if not scale > 0:
            raise ValueError(f"CameraRig.scaled: scale must be > 0, got {scale}")
        k = self.intrinsics.copy()
        k[:, :2] *= scale
        hw = np.maximum(1, np.round(self.hw * scale)).astype(np.int64)
        return replace(self, intrinsics=k, hw=hw)

    def cropped(
        self, camera: int | str, top: int = 0, bottom: int | None = None, left: int = 0, right: int | None = None
    ) -> CameraRig:
        """One camera's image cut to rows [top, bottom) and columns [left, right): cx -= left, cy -= top."""
        i = self.names.index(camera) if isinstance(camera, str) else int(camera)
        h, w = (int(x) for x in self.hw[i])
        bottom, right = h if bottom is None else int(bottom), w if right is None else int(right)
        if not (0 <= top < bottom <= h and 0 <= left < right <= w):
            raise ValueError(
                f"CameraRig.cropped: camera {self.names[i]!r}: rows [{top}, {bottom}) and columns "
                f"[{left}, {right}) must lie inside its {h} x {w} image"
            )
        k, hw = self.intrinsics.copy(), self.hw.copy()
        k[i, 0, 2] -= left
        k[i, 1, 2] -= top
        hw[i] = (bottom - top, right - left)
        return replace(self, intrinsics=k, hw=hw)

    def padded_hw(self, multiple: int = 32) -> tuple[int, int]:
        """The common (H, W) every image is padded to (bottom and right, K unchanged): the largest
        height and width, rounded up to a multiple of `multiple`."""
        h, w = self.hw.max(axis=0)
        return int(-(-h // multiple) * multiple), int(-(-w // multiple) * multiple)

    def jittered(
        self,
        seed: Seed = None,
        yaw_deg: float = 1.0,
        pitch_deg: float = 0.5,
        position_m: float = 0.02,
        focal: float = 0.01,
    ) -> CameraRig:
        """A per-frame calibration perturbation, uniform in +-`yaw_deg` about the ego z axis, +-`pitch_deg`
        about each camera's x axis, +-`position_m` per axis and +-`focal` (relative, fx and fy together).
        Deterministic for an int seed."""
        rng = _rng(seed)
        s = self.num_cameras
        dyaw = np.radians(rng.uniform(-yaw_deg, yaw_deg, s))
        dpitch = np.radians(rng.uniform(-pitch_deg, pitch_deg, s))
        dpos = rng.uniform(-position_m, position_m, (s, 3))
        dfocal = 1.0 + rng.uniform(-focal, focal, s)
        cz, sz, cx, sx = np.cos(dyaw), np.sin(dyaw), np.cos(dpitch), np.sin(dpitch)
        one, zero = np.ones(s), np.zeros(s)
        rz = np.stack([np.stack([cz, -sz, zero], -1), np.stack([sz, cz, zero], -1), np.stack([zero, zero, one], -1)], 1)
        rx = np.stack([np.stack([one, zero, zero], -1), np.stack([zero, cx, -sx], -1), np.stack([zero, sx, cx], -1)], 1)
        rot = np.einsum("sij,sjk,skl->sil", rz, self.cam_to_ego[:, :3, :3], rx)
        c2e = rigid(rot, self.cam_to_ego[:, :3, 3] + dpos)
        k = self.intrinsics.copy()
        k[:, 0, 0] *= dfocal
        k[:, 1, 1] *= dfocal
        return replace(self, intrinsics=k, cam_to_ego=c2e)

    def select(self, names: Sequence[str]) -> CameraRig:
        """The rig with only `names`, in that order."""
        missing = [n for n in names if n not in self.names]
        if missing:
            raise ValueError(f"CameraRig {self.name!r}: no camera(s) {missing}; it has {list(self.names)}")
        idx = np.array([self.names.index(n) for n in names])
        return replace(
            self, names=tuple(names), hw=self.hw[idx], intrinsics=self.intrinsics[idx], cam_to_ego=self.cam_to_ego[idx]
        )

    # -------------------------------------------------------------------------- OpenLane-V2 format
    @classmethod
    def from_openlanev2(
        cls,
        sensor: Mapping,
        hw: Mapping[str, tuple[int, int]] | Sequence | None = None,
        ground_z: float = 0.0,
        name: str = "",
    ) -> CameraRig:
        """A rig from an OpenLane-V2 frame's `sensor` dict, cameras in its order.

        Args:
            sensor: {camera: {"extrinsic": {"rotation": 3x3, "translation": 3}, "intrinsic": {"K": 3x3, ...},
                ...}}; `extrinsic` is camera -> ego.
            hw: image (H, W) per camera (a dict by name or a sequence in order); the frame JSON does
                not store it (read it from the images). None: the subset's native sizes by camera name.
            ground_z: road height in the ego frame (subset A about -0.33, B 0).
            name: the frame file, for errors.
        """
        where = f"{name}: sensor" if name else "sensor"
        if not isinstance(sensor, Mapping) or not sensor:
            raise ValueError(f"{where}: expected a non-empty mapping of cameras, got {type(sensor).__name__}")
        names, rots, trans, ks = [], [], [], []
        for cam, entry in sensor.items():
            try:
                ext, intr = entry["extrinsic"], entry["intrinsic"]
                rot = np.asarray(ext["rotation"], np.float64)
                tr = np.asarray(ext["translation"], np.float64).reshape(-1)
                k = np.asarray(intr["K"], np.float64)
            except (KeyError, TypeError, ValueError) as e:
                raise ValueError(f"{where}.{cam}: missing or malformed extrinsic / intrinsic ({e!r})") from None
            for key, arr, shape in (
                ("extrinsic.rotation", rot, (3, 3)),
                ("extrinsic.translation", tr, (3,)),
                ("intrinsic.K", k, (3, 3)),
            ):
                if arr.shape != shape:
                    raise ValueError(f"{where}.{cam}.{key}: shape {arr.shape}, expected {shape}")
            names.append(str(cam))
            rots.append(rot)
            trans.append(tr)
            ks.append(k)
        if hw is None:
            unknown = [n for n in names if n not in NATIVE_HW]
            if unknown:
                raise ValueError(f"{where}: no native image size known for {unknown}: pass hw")
            sizes = [NATIVE_HW[n] for n in names]
        elif isinstance(hw, Mapping):
            missing = [n for n in names if n not in hw]
            if missing:
                raise ValueError(f"{where}: hw lacks cameras {missing}")
            sizes = [hw[n] for n in names]
        else:
            sizes = list(hw)
        return cls(
            tuple(names),
            np.asarray(sizes),
            np.stack(ks),
            rigid(np.stack(rots), np.stack(trans)),
            ground_z=ground_z,
            name=name,
        )

    def to_openlanev2(self) -> dict:
        """The `sensor` dict of an OpenLane-V2 frame (extrinsic = camera -> ego; no image paths)."""
        return {
            n: {
                "extrinsic": {
                    "rotation": self.cam_to_ego[i, :3, :3].tolist(),
                    "translation": self.cam_to_ego[i, :3, 3].tolist(),
                },
                "intrinsic": {"K": self.intrinsics[i].tolist(), "distortion": [0.0, 0.0, 0.0]},
            }
            for i, n in enumerate(self.names)
        }


# ----------------------------------------------------------------------------------------- presets
# (name, W, H, f, cx, cy, yaw deg, pitch down deg, x, y, z): the research note's tables (one Argoverse 2
# log cross-checked with the OpenLane-V2 tutorial frame; nuScenes log n015 `calibrated_sensor`).
_SUBSET_A = (
    ("ring_front_center", 1550, 2048, 1776.0, 778.0, 1014.0, 0.0, 0.0, 1.64, 0.00, 1.40),
    ("ring_front_left", 2048, 1550, 1688.0, 1031.0, 768.0, 44.9, 2.8, 1.55, 0.20, 1.39),
    ("ring_front_right", 2048, 1550, 1686.0, 1028.0, 766.0, -45.0, 3.0, 1.55, -0.20, 1.40),
    ("ring_rear_left", 2048, 1550, 1684.0, 1029.0, 766.0, 153.1, 0.1, 1.09, 0.13, 1.42),
    ("ring_rear_right", 2048, 1550, 1689.0, 1027.0, 771.0, -152.8, 0.0, 1.10, -0.13, 1.42),
    ("ring_side_left", 2048, 1550, 1688.0, 1028.0, 766.0, 99.2, 2.8, 1.31, 0.28, 1.41),
    ("ring_side_right", 2048, 1550, 1687.0, 1029.0, 765.0, -98.9, 3.0, 1.31, -0.28, 1.40),
)
_SUBSET_B = (
    ("CAM_FRONT", 1600, 900, 1266.4, 816.3, 491.5, 0.3, 0.3, 1.70, 0.02, 1.51),
    ("CAM_FRONT_RIGHT", 1600, 900, 1260.8, 808.0, 495.3, -56.4, 0.8, 1.55, -0.49, 1.50),
    ("CAM_FRONT_LEFT", 1600, 900, 1272.6, 826.6, 479.8, 55.2, -0.1, 1.52, 0.49, 1.51),
    ("CAM_BACK", 1600, 900, 809.2, 829.2, 481.8, 179.9, -1.0, 0.03, 0.00, 1.58),
    ("CAM_BACK_LEFT", 1600, 900, 1256.7, 792.1, 492.8, 108.6, 0.9, 1.04, 0.48, 1.59),
    ("CAM_BACK_RIGHT", 1600, 900, 1259.5, 807.3, 501.2, -110.8, 0.9, 1.01, -0.48, 1.56),
)
#: Road height in each subset's ego frame: A's origin is the rear axle ~0.33 m above the road, B's on it.
GROUND_Z = {"openlanev2_A": -0.33, "openlanev2_B": 0.0}
#: Native image (H, W) of the OpenLane-V2 cameras by name.
NATIVE_HW: dict[str, tuple[int, int]] = {row[0]: (row[2], row[1]) for row in _SUBSET_A + _SUBSET_B}
#: The front camera's rows TopoNet keeps in subset A (portrait 2048 x 1550 -> 1550 x 1550).
SUBSET_A_FRONT_ROWS = (356, 1906)


def front_crop_rows(height: int) -> tuple[int, int]:
    """TopoNet's subset-A front-camera rows [top, bottom) for an image of `height` rows (the native 2048 scaled)."""
    f = height / NATIVE_HW["ring_front_center"][0]
    top, bottom = SUBSET_A_FRONT_ROWS
    return int(round(top * f)), int(round(bottom * f))


def _preset(rows: tuple, ground_z: float, name: str) -> CameraRig:
    a = np.array([r[1:] for r in rows], np.float64)
    k = np.zeros((len(rows), 3, 3))
    k[:, 0, 0] = k[:, 1, 1] = a[:, 2]
    k[:, 0, 2], k[:, 1, 2], k[:, 2, 2] = a[:, 3], a[:, 4], 1.0
    c2e = rigid(look_rotation(a[:, 5], a[:, 6]), a[:, 7:10])
    hw = a[:, [1, 0]].astype(np.int64)
    return CameraRig(tuple(r[0] for r in rows), hw, k, c2e, ground_z=ground_z, name=name)


RIGS = {"openlanev2_A": _SUBSET_A, "openlanev2_B": _SUBSET_B}


def camera_rig(preset: str, scale: float = 1.0) -> CameraRig:
    """A preset rig (`openlanev2_A`: 7 Argoverse 2 ring cameras; `openlanev2_B`: 6 nuScenes cameras),
    its images resized by `scale` (e.g. 1/8 on a CPU)."""
    if preset not in RIGS:
        raise ValueError(f"camera_rig: unknown preset {preset!r} (choose from {sorted(RIGS)})")
    rig = _preset(RIGS[preset], GROUND_Z[preset], preset)
    return rig if scale == 1.0 else rig.scaled(scale)
