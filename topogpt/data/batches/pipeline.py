"""From LaneGraphs to a training batch: augmentation, condition degradation, raster and tokens, batched.

`SampleBuilder` is what a DataLoader's `collate_fn` (`BatchCollator`) runs in the worker processes. It
processes the whole batch as one `LaneGraph.union` (one crop, one Bezier solve, one sort, one raster
scatter for all scenes) instead of scene by scene, which is what makes it fast; every step is the same
code that the per-scene API (`GlobalAugment.__call__`, `LaneTokenizer.encode`, `rasterize`) runs. Tokens,
raster and the crop after augmentation share one box: the tokenizer's `BEVGrid`.

Output keys follow the batch contract of docs/design.md: `tokens` (B, T) int64, `token_mask` (B, T)
bool, `raster` (B, 2, Y, X) float32, the raster of the target lanes (never degraded), `null_condition` (B,) bool,
`graph` (list of the augmented target LaneGraphs, for metrics), plus `skips`, per-reason counts over the batch.
With `degradation` also `condition` (B, 2, Y, X) float32: the degraded raster that pre-training conditions on
(`null_condition` flags its dropped rows). Degradation writes `condition` and nothing else, so a consumer of `raster`
(fine-tuning's flow target) gets the GT raster whatever the data's settings. With `sensors` (a
`CameraRenderer`): `images` (B, S, 3, H, W) uint8 RGB, `intrinsics` (B, S, 3, 3) and `cam_to_ego` (B, S, 4, 4)
float32, `image_hw` (B, S, 2) int64 (each view's size inside its padded canvas), rendered before the augmentation
and moved with it (`topogpt.data.cameras.sensors`); the renderer draws from its own child generator, so the rest of the
batch is the same with and without cameras.
"""

from __future__ import annotations

import zlib
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import torch

from topogpt.data.batches.augment import ConditionDegradation, GlobalAugment
from topogpt.data.cameras.sensors import CameraRenderer, move_rigs
from topogpt.data.scene.lane_graph import LaneGraph
from topogpt.data.scene.raster import Rasterizer
from topogpt.data.scene.tokenizer import LaneTokenizer


@dataclass
class SampleBuilder:
    """Batched sample construction.

    Args:
        tokenizer: the lane tokenizer (its `k` is the points per lane scenes are resampled to; its `bev` is the box
            of the raster and of the crop after augmentation).
        augment: global augmentation, None for none (validation, ablation "without G.A.").
        degradation: condition degradation, None for none (validation, ablation "without C.D.").
        max_length: pad tokens to this length (default: the longest sequence of the batch).
        keep_graphs: also return the augmented target graphs (metrics need them).
        sensors: render cameras for every scene (None: no camera data).
    """

    tokenizer: LaneTokenizer = field(default_factory=LaneTokenizer)
    augment: GlobalAugment | None = None
    degradation: ConditionDegradation | None = None
    max_length: int | None = None
    keep_graphs: bool = True
    sensors: CameraRenderer | None = None

    @property
    def rasterizer(self) -> Rasterizer:
        """The raster of the tokenizer's box."""
        return Rasterizer(self.tokenizer.bev)

    def __call__(
        self,
        graphs: Sequence[LaneGraph],
        rng: np.random.Generator,
        cameras: dict[str, np.ndarray] | None = None,
        bounds: list | None = None,
    ) -> dict[str, Any]:
        """B scenes -> batch dict of numpy arrays (see the module docstring). `cameras`: the scenes' real
        camera data (`images` (B, S, 3, H, W) uint8, `intrinsics`, `cam_to_ego`, `hw` (B, S, 2)), moved with
        the augmentation like rendered ones. `bounds`: the scenes' lane boundaries, for the renderer."""
        n = len(graphs)
        k = self.tokenizer.k
        scenes = [g if g.num_points == k else g.resample(k) for g in graphs]
        union = LaneGraph.union(scenes)
        if self.augment is not None:
            bev = self.tokenizer.bev
            params = self.augment.sample(rng, n)  # drawn as GlobalAugment.union draws them
            union = self.augment.apply_union(union, *params).crop(bev.x_range, bev.y_range)  # back into the box
        rasterizer = self.rasterizer
        raster = rasterizer.union(union, n)  # the target's raster: the GT, never degraded
        condition, null = None, np.zeros(n, bool)
        if self.degradation is not None:
            cond, null = self.degradation.union(union, n, rng)
            condition = rasterizer.union(cond, n)
        ids, mask, stats = self.tokenizer.encode_union(union, n, self.max_length)
        skips = dict(union.skips)
        for name, row in zip(("lanes_over_cap", "clipped_control_coords", "collapsed_lanes"), stats, strict=False):
            if row.any():
                skips[name] = int(row.sum())
        out: dict[str, Any] = {
            "tokens": ids,
            "token_mask": mask,
            "raster": raster,
            "null_condition": null,
            "skips": skips,
        }
        if condition is not None:
            out["condition"] = condition
        if self.keep_graphs:
            out["graph"] = union.split(n, names=[g.name for g in graphs])
        if cameras is not None:
            cams = move_rigs(cameras, *params, channels_first=True) if self.augment is not None else cameras
            out["images"] = np.ascontiguousarray(cams["images"])
            out["intrinsics"] = np.asarray(cams["intrinsics"], np.float32)
            out["cam_to_ego"] = np.asarray(cams["cam_to_ego"], np.float32)
            out["image_hw"] = np.array(cams["hw"], np.int64)
        elif self.sensors is not None:
            cams = self.sensors(scenes, rng.spawn(1)[0], bounds)
            if self.augment is not None:
                cams = move_rigs(cams, *params)
            out["images"] = np.ascontiguousarray(cams["images"].transpose(0, 1, 4, 2, 3))  # (B, S, 3, H, W)
            out["intrinsics"] = cams["intrinsics"].astype(np.float32)
            out["cam_to_ego"] = cams["cam_to_ego"].astype(np.float32)
            out["image_hw"] = np.array(cams["hw"], np.int64)
        return out


class BatchCollator:
    """`collate_fn` turning a list of LaneGraphs into a torch batch via a `SampleBuilder`.

    The augmentation of a batch is drawn from a generator seeded by `seed` and the batch's scene ids,
    so it does not depend on the worker that builds the batch, on the number of workers, or on
    whether the run was resumed from a checkpoint: the same scenes in the same batch always get the
    same augmentation, and shuffling makes every epoch's batches (so their draws) new.
    """

    def __init__(self, builder: SampleBuilder, seed: int = 0) -> None:
        self.builder = builder
        self.seed = seed
        self.skips: Counter[str] = Counter()

    def generator(self, graphs: list[LaneGraph]) -> np.random.Generator:
        """The batch's generator (see the class docstring)."""
        key = zlib.crc32("\0".join(g.name for g in graphs).encode())
        sizes = zlib.crc32(np.array([g.num_lanes for g in graphs], np.int64).tobytes())
        return np.random.default_rng([self.seed, key, sizes])

    def __call__(self, items: list[Any]) -> dict[str, Any]:
        if items and isinstance(items[0], dict):  # camera frames: {graph, images, intrinsics, cam_to_ego, hw}
            graphs = [it["graph"] for it in items]
            cams = {k: _stack_padded([it[k] for it in items]) for k in ("images", "intrinsics", "cam_to_ego", "hw")}
            out = self.builder(graphs, self.generator(graphs), cameras=cams)
        elif items and isinstance(items[0], tuple):  # (graph, boundaries) of a DataModule with rendered cameras
            graphs = [it[0] for it in items]
            out = self.builder(graphs, self.generator(graphs), bounds=[it[1] for it in items])
        else:
            graphs = items
            out = self.builder(graphs, self.generator(graphs))
        self.skips.update(out["skips"])
        return {
            "tokens": torch.from_numpy(out["tokens"]),
            "token_mask": torch.from_numpy(out["token_mask"]),
            "raster": torch.from_numpy(out["raster"]),
            "null_condition": torch.from_numpy(out["null_condition"]),
            "graph": out.get("graph", []),
            "scene_id": [g.name for g in graphs],
            **{
                key: torch.from_numpy(out[key])
                for key in ("condition", "images", "intrinsics", "cam_to_ego", "image_hw")
                if key in out
            },
        }


def before_forking_workers(num_workers: int) -> None:
    """Turn OpenCV's own threads off in this process before its DataLoader forks `num_workers` > 0 workers.

    OpenCV's pthreads pool is not fork-safe: a pool this process started (the rasterizer, the point-level metrics of
    validation, a resize) is copied into a forked worker as locks and queues without their threads, and the worker's
    first parallel call (`cv2.resize`, `cv2.cvtColor` of the camera pipeline) can wait on them for ever, which hangs
    the whole run (a DDP rank). The workers are the parallelism, so OpenCV runs sequentially here and in them (as
    MMCV's `setup_multi_processes` does).
    """
    if num_workers > 0:
        cv2.setNumThreads(0)


def _stack_padded(arrays: list[np.ndarray]) -> np.ndarray:
    """Stack arrays of one rank, zero-padding every axis to the largest size (images of different sizes)."""
    shape = np.max([a.shape for a in arrays], axis=0)
    if all(a.shape == tuple(shape) for a in arrays):
        return np.stack(arrays)
    out = np.zeros((len(arrays), *shape), arrays[0].dtype)
    for i, a in enumerate(arrays):
        out[(i, *(slice(0, n) for n in a.shape))] = a
    return out


def condition_of(batch: dict[str, Any]) -> Any:
    """The raster a pre-training batch conditions on: `condition` where the data degrades it, else `raster`."""
    return batch["condition"] if "condition" in batch else batch["raster"]
