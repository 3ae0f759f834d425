"""Camera images -> BEV features -> scene tokens: the fine-tuning stage's image encoder (Simple-BEV style).

Three stages, each a module of its own:

- `ImageBackbone` (`topogpt.models.backbone`): a torchvision ResNet (18 / 34 / 50) cut after layer3, with Simple-BEV's
  `Encoder_res50` fusion (layer3 upsampled x2 onto layer2, two 3x3 conv + InstanceNorm + ReLU, a 1x1 conv to C):
  a stride-8 feature map per view.
- `BEVLift`: Simple-BEV's parameter-free bilinear lifting (`utils/vox.py::unproject_image_to_mem`), but with the
  voxel grid built directly in the EGO frame (x forward, y left, z up, metres) on the `BEVGrid` box, so the BEV
  map, the GT raster and the token grid share one convention (Simple-BEV attaches its grid to a reference camera;
  we do not). Every voxel centre is projected into every camera, sampled bilinearly and averaged over the
  cameras that see it (the projection validity is the mask, not Simple-BEV's `|feature| > 0`).
- `BEVEncoder`: backbone + lift + Simple-BEV's BEV compressor (Conv3x3(C*Z -> C) + InstanceNorm + GELU), then
  stride-2 convs and an adaptive average pool down to the scene-token grid, flattened row-major and projected
  to the ALST width by Linear + LayerNorm (as `SceneEncoder` does for the raster).

Pixel convention (OpenCV, `topogpt.data.cameras.rig`): pixel (u, v) = (column, row) with pixel centres at integer
coordinates; image pixel i covers [i - 0.5, i + 0.5). A feature map of Wf columns computed from an image of W
columns covers the same extent, so u_f = (u + 0.5) * Wf / W - 0.5 (the resize / align_corners=False rule;
Simple-BEV's `scale_intrinsics` uses u * Wf / W, a shift of about half a feature pixel at stride 8).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.utils.checkpoint import checkpoint as activation_checkpoint

from topogpt.data.scene.bev import BEVGrid
from topogpt.models.backbone import ImageBackbone, resolve_weights  # noqa: F401 - re-exported: the encoder's first stage
from topogpt.models.scene_encoder import _groups

_EPS = 1e-6  # camera-frame depth threshold and the clamp of the projection's denominator (Simple-BEV)


# ------------------------------------------------------------------------------------------- sampling
def sample_features(features: torch.Tensor, pixels: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """Bilinear samples of a feature map at continuous pixel coordinates: THE grid_sample helper of the encoder.

    Convention: `pixels` are (u, v) = (column, row) of this feature map with pixel centres at integers (OpenCV).
    They are normalised as x = (2u + 1) / Wf - 1, y = (2v + 1) / Hf - 1 and sampled with
    `F.grid_sample(align_corners=False)`, whose corners are the map's outer edges (-0.5 and Wf - 0.5): so
    integer (u, v) returns features[..., v, u] and a half-pixel position the mean of the two neighbours. (Simple-BEV
    `utils/geom.py::normalize_grid2d` uses 2u / (Wf - 1) - 1 with align_corners=False, a sub-pixel scale error.)
    Outside the map the samples blend with zeros (padding_mode="zeros"): 0 from u <= -1 or u >= Wf on. Sampling
    runs in float32 (autocast off), since bf16 coordinates are off by up to a pixel; the result has features' dtype.

    Args:
        features: (B, C, Hf, Wf) feature map.
        pixels: (B, ..., 2) (u, v) sample positions in feature-map pixels.
        valid: optional (B, ...) bool; samples where it is False are exactly 0.

    Returns:
        (B, C, ...) samples.
    """
    if features.ndim != 4:
        raise ValueError(f"sample_features: features must be (B, C, Hf, Wf), got {tuple(features.shape)}")
    b, c, hf, wf = features.shape
    if pixels.ndim < 2 or pixels.shape[0] != b or pixels.shape[-1] != 2:
        raise ValueError(f"sample_features: pixels must be ({b}, ..., 2), got {tuple(pixels.shape)}")
    lead = pixels.shape[1:-1]
    if valid is not None and tuple(valid.shape) != (b, *lead):
        raise ValueError(f"sample_features: valid must be {(b, *lead)}, got {tuple(valid.shape)}")
    with torch.autocast(device_type=features.device.type, enabled=False):
        px = pixels.reshape(b, 1, -1, 2).float()  # (B, ..., 2) -> (B, 1, P, 2)
        grid = (2 * px + 1) / px.new_tensor([wf, hf]) - 1
        out = F.grid_sample(features.float(), grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    out = out.reshape(b, c, *lead).to(features.dtype)  # (B, C, 1, P) -> (B, C, ...)
    if valid is not None:
        out = out.masked_fill(~valid[:, None].bool(), 0.0)
    return out


# ------------------------------------------------------------------------------------------- lifting
def _check_cameras(
    where: str,
    b: int,
    s: int,
    intrinsics: torch.Tensor,
    cam_to_ego: torch.Tensor,
    image_hw: torch.Tensor | None,
) -> None:
    for name, value, tail in (("intrinsics", intrinsics, (3, 3)), ("cam_to_ego", cam_to_ego, (4, 4))):
        if tuple(value.shape) != (b, s, *tail):
            raise ValueError(f"{where}: {name} must be {(b, s, *tail)} (B, S, ...), got {tuple(value.shape)}")
    if image_hw is not None and tuple(image_hw.shape) != (b, s, 2):
        raise ValueError(f"{where}: image_hw must be {(b, s, 2)} (B, S, (h, w)), got {tuple(image_hw.shape)}")


class BEVLift(nn.Module):
    """Simple-BEV bilinear lifting onto an ego-frame voxel grid: (B, S, C, Hf, Wf) -> (B, C * Z, Y, X).

    Voxels: Y x X cells over the `bev` box, exactly the raster of that size (row r over y ascending from
    y_range[0], column c over x ascending from x_range[0]; cell (r, c) centre (x0 + (c + 0.5) dx,
    y0 + (r + 0.5) dy)) times `z_bins` height bins over `z_range` (bin k centre z0 + (k + 0.5) dz). Ego frame,
    metres. Centre the z range on the road: `CameraRig.ground_z` is about -0.33 in subset A, 0 in subset B.

    Per camera (a Python loop over S only; batch and voxels are vectorised): voxel centres -> camera frame with
    inverse(cam_to_ego); depth z > 1e-6 (the denominator clamped there, as Simple-BEV); pixels with K scaled to
    the feature map, u_f = (u + 0.5) Wf / W - 0.5 (module docstring); valid iff -0.5 < u_f < w * Wf / W - 0.5
    and -0.5 < v_f < h * Hf / H - 0.5, with (h, w) the view's valid size inside the padded canvas (padding,
    bottom / right, never counts); `sample_features`. The masked sum and the count of seeing cameras are
    accumulated camera by camera (never S volumes at once); the result is their ratio, exactly 0 where no camera
    sees a voxel. Geometry and sampling run in float32 with autocast off.

    Args:
        bev: the BEV box.
        cells: (Y, X) voxel cells (rows, columns).
        z_range: (z0, z1) height range, metres, ego frame.
        z_bins: Z.
        checkpoint: activation checkpointing per camera (recomputes each camera's sampling in backward).
    """

    def __init__(
        self,
        bev: BEVGrid,
        cells: tuple[int, int],
        z_range: tuple[float, float] = (-3.0, 2.0),
        z_bins: int = 8,
        checkpoint: bool = False,
    ) -> None:
        super().__init__()
        self.bev = BEVGrid.coerce(bev)
        self.cells = (int(cells[0]), int(cells[1]))
        self.z_range = (float(z_range[0]), float(z_range[1]))
        self.z_bins = int(z_bins)
        self.checkpoint = checkpoint
        if min(self.cells) < 1 or self.z_bins < 1 or not self.z_range[1] > self.z_range[0]:
            raise ValueError(f"BEVLift: need cells >= 1, z_bins >= 1, z1 > z0; got {cells}, {z_bins}, {z_range}")
        centres = self.voxel_centres().reshape(-1, 3)  # (Z, Y, X, 3) -> (P, 3)
        homog = torch.cat([centres, torch.ones_like(centres[:, :1])], dim=1)  # (P, 3) -> (P, 4)
        self.register_buffer("centres", homog, persistent=False)

    def voxel_centres(self) -> torch.Tensor:
        """(Z, Y, X, 3) voxel centres (x, y, z), ego frame, metres, float32."""

        def axis(lo: float, hi: float, n: int) -> torch.Tensor:
            return (lo + (torch.arange(n, dtype=torch.float64) + 0.5) * (hi - lo) / n).float()

        (ny, nx), (x0, x1), (y0, y1) = self.cells, self.bev.x_range, self.bev.y_range
        z, y, x = torch.meshgrid(
            axis(*self.z_range, self.z_bins), axis(y0, y1, ny), axis(x0, x1, nx), indexing="ij"
        )  # (Z, Y, X) each
        return torch.stack([x, y, z], dim=-1)  # (Z, Y, X) -> (Z, Y, X, 3)

    def _camera(
        self, feat: torch.Tensor, k_feat: torch.Tensor, ego_to_cam: torch.Tensor, hw_feat: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One camera: (B, C, Hf, Wf) features -> (B, C, P) masked samples and (B, P) float validity."""
        with torch.autocast(device_type=feat.device.type, enabled=False):
            cam = torch.einsum("bij,pj->bpi", ego_to_cam, self.centres)  # (B, 3, 4) x (P, 4) -> (B, P, 3)
            depth = cam[..., 2]
            uvw = torch.einsum("bij,bpj->bpi", k_feat, cam)  # (B, 3, 3) x (B, P, 3) -> (B, P, 3)
            uv = uvw[..., :2] / depth.clamp(min=_EPS)[..., None]  # (B, P, 3) -> (B, P, 2)
            hf, wf = hw_feat[:, None, 0], hw_feat[:, None, 1]  # (B, 1) each
            u, v = uv[..., 0], uv[..., 1]
            valid = (depth > _EPS) & (u > -0.5) & (u < wf - 0.5) & (v > -0.5) & (v < hf - 0.5)
            # invalid voxels sample at (-2, -2), where both bilinear neighbours are outside the map: exactly 0, and no
            # gradient reaches the features from there, so no mask is needed (also off-grid: far-off, near-0 depth)
            uv = torch.where(valid[..., None], uv, -2.0)
            samples = sample_features(feat.float(), uv)  # (B, C, P), 0 where not valid
        return samples, valid.float()

    def forward(
        self,
        features: torch.Tensor,
        intrinsics: torch.Tensor,
        cam_to_ego: torch.Tensor,
        image_hw: torch.Tensor | None,
        image_size: tuple[int, int],
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Lift per-view features onto the ego voxel grid.

        Args:
            features: (B, S, C, Hf, Wf) per-view feature maps of the padded (H, W) canvas.
            intrinsics: (B, S, 3, 3) K in IMAGE pixels of the canvas (OpenCV, pixel centres at integers).
            cam_to_ego: (B, S, 4, 4) camera -> ego transforms (OpenCV camera axes: x right, y down, z forward).
            image_hw: (B, S, 2) each view's valid (h, w) inside the canvas (image at the top left, padding bottom
                / right); None: the whole canvas.
            image_size: (H, W) of the padded canvas the features were computed from.

        Returns:
            bev (B, C * Z, Y, X) in features' dtype, channel c * Z + k = channel c at height bin k; count
            (B, Z, Y, X) float32, the number of cameras that see each voxel (0 => those features are exactly 0).
        """
        # B batch, S cameras, C channels, Hf/Wf feature pixels, Z/Y/X voxel cells, P = Z * Y * X voxels
        if features.ndim != 5:
            raise ValueError(f"BEVLift: features must be (B, S, C, Hf, Wf), got {tuple(features.shape)}")
        b, s, c, hf, wf = features.shape
        _check_cameras("BEVLift", b, s, intrinsics, cam_to_ego, image_hw)
        h, w = int(image_size[0]), int(image_size[1])
        sx, sy = wf / w, hf / h
        dev = features.device
        with torch.autocast(device_type=dev.type, enabled=False):
            # image pixel u -> feature pixel (u + 0.5) sx - 0.5, folded into K (exact: an affine map of (u, v))
            to_feat = torch.tensor([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1]], dtype=torch.float64)
            k_feat = (to_feat.to(dev) @ intrinsics.to(dev, torch.float64)).float()  # (B, S, 3, 3)
            ego_to_cam = torch.linalg.inv(cam_to_ego.to(dev, torch.float64))[..., :3, :].float()  # (B, S, 3, 4)
            if image_hw is None:
                hw_feat = torch.tensor([hf, wf], dtype=torch.float32, device=dev).expand(b, s, 2)
            else:
                hw_feat = image_hw.to(dev, torch.float32) * torch.tensor([sy, sx], device=dev)  # (B, S, 2)
            acc = torch.zeros(b, c, self.centres.shape[0], device=dev)  # (B, C, P) running masked sum
            count = torch.zeros(b, self.centres.shape[0], device=dev)  # (B, P) cameras seeing each voxel
            for i in range(s):
                args = (features[:, i], k_feat[:, i], ego_to_cam[:, i], hw_feat[:, i])
                if self.checkpoint and torch.is_grad_enabled() and features.requires_grad:
                    samples, valid = activation_checkpoint(self._camera, *args, use_reentrant=False)
                else:
                    samples, valid = self._camera(*args)
                acc.add_(samples)
                count.add_(valid)
            vox = acc / count.clamp(min=1.0)[:, None]  # (B, C, P)
        (ny, nx), nz = self.cells, self.z_bins
        bev = vox.to(features.dtype).reshape(b, c * nz, ny, nx)  # (B, C, P) -> (B, C * Z, Y, X)
        return bev, count.reshape(b, nz, ny, nx)  # (B, P) -> (B, Z, Y, X)


# ------------------------------------------------------------------------------------------- encoder
@dataclass(frozen=True)
class BEVEncoderConfig:
    """`BEVEncoder` settings of a fine-tuning run (the token grid and width follow the pre-trained model).

    Args:
        depth: ResNet depth (50: the paper's; 18 for CPU runs).
        weights: None (random init), a torchvision weights name ("IMAGENET1K_V1"; downloaded once where there is
            internet) or a local state-dict file. "None" / "null" (how a command line's null can arrive in a
            nested field) mean None.
        channels: C of the fused image features and of the BEV map.
        cells: (Y, X) BEV cells of the lift; None = half the raster's resolution.
        z_range: metres of the voxel grid's height in the ego frame.
        z_bins: voxel layers (folded into channels).
        checkpoint: activation checkpointing in the backbone and the lift (memory at the paper's sizes).
    """

    depth: int = 50
    weights: str | None = None
    channels: int = 128
    cells: tuple[int, int] | None = None
    z_range: tuple[float, float] = (-3.0, 2.0)
    z_bins: int = 8
    checkpoint: bool = False

    def __post_init__(self) -> None:
        if isinstance(self.weights, str) and self.weights.strip().lower() in ("", "none", "null"):
            object.__setattr__(self, "weights", None)


class BEVEncoder(nn.Module):
    """Multi-view images -> (B, N, D) scene tokens (and the (B, C, Y, X) BEV map, e.g. for a height head).

    `ImageBackbone` -> `BEVLift` -> compressor Conv3x3(C * Z -> C) + InstanceNorm + GELU (Simple-BEV
    `do_rgbcompress`) -> `bev`; then as many stride-2 Conv3x3 + GroupNorm + GELU blocks as keep the map at least
    the token grid, an adaptive average pool to exactly `grid`, row-major flattening (token i * cols + j is grid
    cell (i, j); rows over y, columns over x, like the raster and `SceneEncoder`), Linear(C -> D) + LayerNorm.

    Args:
        bev: the BEV box (the DataModule's, so lanes, raster and BEV features agree).
        grid: (rows, cols) of the scene-token grid, N = rows * cols.
        width: D, the ALST width.
        depth: ResNet depth (18, 34, 50).
        weights: backbone weights (`resolve_weights`).
        channels: C, feature channels of the backbone, the lift and the BEV map.
        cells: (Y, X) BEV cells; None: the raster at half resolution, bev.raster_size // 2.
        z_range: lift height range, metres, ego frame.
        z_bins: Z.
        checkpoint: activation checkpointing in the backbone and per camera in the lift.
        frozen_bn: BatchNorm of the backbone kept in eval mode.
    """

    def __init__(
        self,
        bev: BEVGrid,
        grid: tuple[int, int],
        width: int,
        depth: int = 50,
        weights: str | os.PathLike | None = None,
        channels: int = 128,
        cells: tuple[int, int] | None = None,
        z_range: tuple[float, float] = (-3.0, 2.0),
        z_bins: int = 8,
        checkpoint: bool = False,
        frozen_bn: bool = True,
    ) -> None:
        super().__init__()
        bev = BEVGrid.coerce(bev)
        cells = tuple(max(1, n // 2) for n in bev.raster_size) if cells is None else (int(cells[0]), int(cells[1]))
        self.grid = (int(grid[0]), int(grid[1]))
        if not (1 <= self.grid[0] <= cells[0] and 1 <= self.grid[1] <= cells[1]):
            raise ValueError(f"BEVEncoder: grid {grid} must be >= 1 and at most the BEV cells {cells}")
        self.backbone = ImageBackbone(depth, weights, channels, frozen_bn=frozen_bn, checkpoint=checkpoint)
        self.lift = BEVLift(bev, cells, z_range, z_bins, checkpoint=checkpoint)
        self.compress = nn.Sequential(
            nn.Conv2d(channels * z_bins, channels, 3, padding=1, bias=False), nn.InstanceNorm2d(channels), nn.GELU()
        )
        blocks, (ny, nx) = [], cells
        while -(-ny // 2) >= self.grid[0] and -(-nx // 2) >= self.grid[1] and (ny, nx) != (1, 1):
            blocks += [
                nn.Conv2d(channels, channels, 3, stride=2, padding=1, bias=False),
                nn.GroupNorm(_groups(channels), channels),
                nn.GELU(),
            ]
            ny, nx = -(-ny // 2), -(-nx // 2)
        self.down = nn.Sequential(*blocks)
        self.pool = nn.AdaptiveAvgPool2d(self.grid)
        self.proj = nn.Linear(channels, width)
        self.norm = nn.LayerNorm(width)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Kaiming for the BEV convs, a small normal for the token projection (the backbone keeps its init)."""
        for m in (*self.compress.modules(), *self.down.modules()):
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, nonlinearity="relu")
        nn.init.normal_(self.proj.weight, std=0.02)
        nn.init.zeros_(self.proj.bias)

    def forward(
        self,
        images: torch.Tensor,
        intrinsics: torch.Tensor,
        cam_to_ego: torch.Tensor,
        image_hw: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """Encode a batch of multi-view frames.

        Args:
            images: (B, S, 3, Hi, Wi) RGB canvases, uint8 (0..255) or float in [0, 1]; each view at the top left,
                padded bottom / right.
            intrinsics: (B, S, 3, 3) K in canvas pixels (OpenCV).
            cam_to_ego: (B, S, 4, 4) camera -> ego.
            image_hw: (B, S, 2) valid (h, w) of each view in the canvas; None: the whole canvas.

        Returns:
            `tokens` (B, N, D) row-major over `grid`; `bev` (B, C, Y, X) the compressed BEV map (channels-last in
            memory); `count` (B, Z, Y, X) cameras seeing each voxel.
        """
        # B batch, S cameras, C channels, Hi/Wi image, Hf/Wf features, Z/Y/X BEV cells, N tokens, D width
        if images.ndim != 5 or images.shape[2] != 3:
            raise ValueError(f"BEVEncoder: images must be (B, S, 3, Hi, Wi), got {tuple(images.shape)}")
        b, s, _, h, w = images.shape
        _check_cameras("BEVEncoder", b, s, intrinsics, cam_to_ego, image_hw)
        f = self.backbone(images.flatten(0, 1))  # (B, S, 3, Hi, Wi) -> (B * S, C, Hf, Wf)
        f = f.unflatten(0, (b, s))  # (B * S, C, Hf, Wf) -> (B, S, C, Hf, Wf)
        vox, count = self.lift(f, intrinsics, cam_to_ego, image_hw, (h, w))  # -> (B, C * Z, Y, X), (B, Z, Y, X)
        vox = vox.contiguous(memory_format=torch.channels_last)  # the BEV convs run channels-last, as the backbone
        bev = self.compress(vox)  # (B, C * Z, Y, X) -> (B, C, Y, X)
        t = self.pool(self.down(bev))  # (B, C, Y, X) -> (B, C, rows, cols)
        t = t.flatten(2).transpose(1, 2)  # (B, C, rows, cols) -> (B, N, C)
        tokens = self.norm(self.proj(t))  # (B, N, C) -> (B, N, D)
        return {"tokens": tokens, "bev": bev, "count": count}
