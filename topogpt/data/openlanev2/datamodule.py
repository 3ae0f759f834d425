"""OpenLane-V2 (subsets A and B) as camera batches of the docs/design.md contract.

    dm = OpenLaneV2DataModule(root="data/OpenLane-V2", subset="A", image_scale=0.25)

Layout read (the devkit's, docs/cameras.md): `<root>/data_dict_subset_<X>_<split>.pkl` (the collected
frames, keyed by (split, segment_id, timestamp)) when present, else the frame files
`<root>/<split>/<segment_id>/info/<timestamp>.json`; images at `<root>/<image_path>`. A frame's cameras are
read in the subset's order (the front camera first), `extrinsic` is camera -> ego, K per frame. GT lanes
(201 points in train, 11 elsewhere, with z) become a LaneGraph, `topology_lclc` its edges; frames without
`annotation` (test) have no lanes.

`OpenLaneV2Index` reads a split once into compact numpy arrays (no per-frame Python objects) before the
loader workers fork. Every malformed input raises `OpenLaneV2Error` naming the file and the field: a
camera missing, a matrix of the wrong shape, NaN in K, a topology of the wrong size, a missing image.

Images follow TopoNet's pipeline (`ImagePipeline`): RGB; in training a photometric distortion per view
(brightness, contrast, saturation, hue, channel swap, each with p = 0.5) on the 0..255 values; subset A's
portrait front camera cropped to rows 356:1906 of its native 2048 (cy shifted); one scale for all views
(K scaled); padded at the bottom / right to a multiple of 32. They stay uint8 (the model normalises).

Splits: the official ones, training without the four map-change logs of each subset (TopoNet's
`MAP_CHANGE_LOGS`), or `split_mode="geographic"`: frames are grouped by region of the city frame (`pose`,
`region_size` metres) per source log's city-agnostic frame, every region goes wholly to training or
validation, and training frames within `region_margin` metres of a validation frame are dropped, so no
validation road was seen in training.
"""

from __future__ import annotations

import json
import logging
import multiprocessing as mp
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import lightning as L
import numpy as np
import torch
from scipy.spatial import cKDTree

from topogpt.data.batches.augment import ConditionDegradation, GlobalAugment
from topogpt.data.batches.pipeline import BatchCollator, SampleBuilder, before_forking_workers
from topogpt.data.cameras.rig import front_crop_rows
from topogpt.data.openlanev2.format import OpenLaneV2Error, load_pickle, parse_annotation
from topogpt.data.scene.bev import PAPER_BEV, BEVGrid
from topogpt.data.scene.lane_graph import LaneGraph
from topogpt.data.scene.tokenizer import TokenizerConfig

log = logging.getLogger(__name__)

CAMERAS = {
    "A": ("ring_front_center", "ring_front_left", "ring_front_right", "ring_rear_left", "ring_rear_right",
          "ring_side_left", "ring_side_right"),
    "B": ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT"),
}  # fmt: skip
#: Logs whose HD-map GT does not match the imagery, left out of training (TopoNet's MAP_CHANGE_LOGS).
MAP_CHANGE_LOGS = {
    "A": ("75e8adad-50a6-3245-8726-5e612db3d165", "54bc6dbc-ebfb-3fba-b5b3-57f88b4b79ca",
          "af170aac-8465-3d7b-82c5-64147e94af7d", "6e106cf8-f6dd-38f6-89c8-9be7a71e7275"),
    "B": ("a6daedc3063b421cb3a05019e545f925", "02f1e5e2fc544798aad223f5ae5e8440",
          "55638ae3a8b34572aef756ee7fbce0df", "20ec831deb0f44e397497198cbe5a97c"),
}  # fmt: skip


def _array(value: Any, shape: tuple[int, ...], where: str) -> np.ndarray:
    try:
        arr = np.asarray(value, np.float64)
    except (TypeError, ValueError, OverflowError) as e:
        raise OpenLaneV2Error(f"{where}: not a number array ({e})") from None
    if arr.shape != shape:
        raise OpenLaneV2Error(f"{where}: shape {arr.shape}, expected {shape}")
    if not np.isfinite(arr).all():
        raise OpenLaneV2Error(f"{where}: not finite (NaN or inf)")
    return arr


def _ranges(offsets: np.ndarray, items: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rows offsets[i]:offsets[i + 1] of every item i, concatenated, and each item's count."""
    counts = offsets[items + 1] - offsets[items]
    rows = np.repeat(offsets[items], counts) + np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    return rows.astype(np.int64), counts


@dataclass
class OpenLaneV2Index:
    """One split's frames as compact arrays (F frames, S cameras, L lanes, P points, E edges).

    Attributes:
        root: the dataset root; keys: (F, 3) str (split, segment_id, timestamp); source_id: (F,) str (log);
        images: (F, S) str image paths relative to `root`; intrinsics (F, S, 3, 3), cam_to_ego (F, S, 4, 4),
        pose (F, 4, 4) ego -> city, float64; points (P, 3) float32 lane points, lane_start (L + 1,) into
        them, frame_lanes (F + 1,) into the lanes, edges (E, 2) int32 within a frame, frame_edges (F + 1,),
        annotated (F,) bool; cameras: the S names.
    """

    root: Path
    cameras: tuple[str, ...]
    keys: np.ndarray
    source_id: np.ndarray
    images: np.ndarray
    intrinsics: np.ndarray
    cam_to_ego: np.ndarray
    pose: np.ndarray
    points: np.ndarray
    lane_start: np.ndarray
    frame_lanes: np.ndarray
    edges: np.ndarray
    frame_edges: np.ndarray
    annotated: np.ndarray

    def __len__(self) -> int:
        return len(self.keys)

    @classmethod
    def read(cls, root: str | Path, subset: str, split: str) -> OpenLaneV2Index:
        """The frames of `split` (from the collected pickle if present, else the frame JSONs)."""
        root = Path(root)
        pkl = root / f"data_dict_subset_{subset}_{split}.pkl"
        if pkl.exists():
            frames = load_pickle(pkl)  # the devkit pickle through the restricted unpickler
            if not isinstance(frames, dict):
                raise OpenLaneV2Error(f"{pkl}: expected a dict of frames, got {type(frames).__name__}")
            items = [(f"{pkl}: frame {k!r}", k, v) for k, v in frames.items()]  # every message names the frame
        else:
            files = sorted((root / split).glob("*/info/*.json"))
            files = [f for f in files if not f.name.endswith("-ls.json")]
            if not files:
                raise OpenLaneV2Error(f"{root}: neither {pkl.name} nor {split}/<segment>/info/<timestamp>.json found")
            items = []
            for f in files:
                try:
                    frame = json.loads(f.read_text())
                except (OSError, json.JSONDecodeError) as e:
                    raise OpenLaneV2Error(f"{f}: not a readable frame JSON ({e})") from None
                items.append((str(f), (split, f.parent.parent.name, f.stem), frame))
        return cls._build(root, subset, items)

    @classmethod
    def _build(cls, root: Path, subset: str, items: list) -> OpenLaneV2Index:
        cams = CAMERAS[subset]
        s = len(cams)
        f_n = len(items)
        keys, sources, images = [], [], np.empty((f_n, s), object)
        k = np.zeros((f_n, s, 3, 3))
        c2e = np.tile(np.eye(4), (f_n, s, 1, 1))
        pose = np.tile(np.eye(4), (f_n, 1, 1))
        pts, lane_n, frame_l, edges, frame_e = [], [], [0], [], [0]
        annotated = np.zeros(f_n, bool)
        for i, (where, key, frame) in enumerate(items):
            if not isinstance(frame, dict) or "sensor" not in frame:
                raise OpenLaneV2Error(f"{where}: frame {key}: no 'sensor'")
            keys.append(tuple(str(x) for x in key))
            sources.append(str((frame.get("meta_data") or {}).get("source_id", "")))
            sensor = frame["sensor"]
            for c, cam in enumerate(cams):
                if cam not in sensor:
                    raise OpenLaneV2Error(f"{where}: sensor: camera {cam!r} missing (has {sorted(sensor)})")
                entry = sensor[cam]
                try:
                    images[i, c] = str(entry["image_path"])
                    ext, intr = entry["extrinsic"], entry["intrinsic"]
                    rot, tr, kk = ext["rotation"], ext["translation"], intr["K"]
                except (KeyError, TypeError) as e:
                    raise OpenLaneV2Error(f"{where}: sensor.{cam}: missing {e}") from None
                c2e[i, c, :3, :3] = _array(rot, (3, 3), f"{where}: sensor.{cam}.extrinsic.rotation")
                c2e[i, c, :3, 3] = _array(tr, (3,), f"{where}: sensor.{cam}.extrinsic.translation")
                k[i, c] = _array(kk, (3, 3), f"{where}: sensor.{cam}.intrinsic.K")
                if not (k[i, c, 0, 0] > 0 and k[i, c, 1, 1] > 0):
                    raise OpenLaneV2Error(f"{where}: sensor.{cam}.intrinsic.K: focal lengths must be > 0")
            if "pose" in frame:
                pose[i, :3, :3] = _array(frame["pose"].get("rotation"), (3, 3), f"{where}: pose.rotation")
                pose[i, :3, 3] = _array(frame["pose"].get("translation"), (3,), f"{where}: pose.translation")
            ann = frame.get("annotation")
            if ann is not None:
                annotated[i] = True
                lanes, topo = parse_annotation(ann, where, strict=False)
                pts += lanes
                lane_n += [len(q) for q in lanes]
                e = np.argwhere(topo > 0.5)
                e = e[e[:, 0] != e[:, 1]]
                edges.append(e.astype(np.int32))
            frame_e.append(frame_e[-1] + (len(edges[-1]) if ann is not None else 0))
            frame_l.append(frame_l[-1] + (len(lanes) if ann is not None else 0))
        bad = ~np.all(np.abs(np.einsum("fsji,fsjk->fsik", c2e[..., :3, :3], c2e[..., :3, :3]) - np.eye(3)) < 1e-4,
                      axis=(2, 3))  # fmt: skip
        if bad.any():
            i, c = np.argwhere(bad)[0]
            raise OpenLaneV2Error(f"{items[i][0]}: sensor.{cams[c]}.extrinsic.rotation: not a rotation")
        return cls(
            root=root,
            cameras=cams,
            keys=np.array(keys, dtype=str).reshape(-1, 3),
            source_id=np.array(sources, dtype=str),
            images=images.astype(str),
            intrinsics=k,
            cam_to_ego=c2e,
            pose=pose,
            points=np.concatenate(pts) if pts else np.zeros((0, 3), np.float32),
            lane_start=np.concatenate([[0], np.cumsum(lane_n)]).astype(np.int64),
            frame_lanes=np.asarray(frame_l, np.int64),
            edges=np.concatenate(edges) if edges else np.zeros((0, 2), np.int32),
            frame_edges=np.asarray(frame_e, np.int64),
            annotated=annotated,
        )

    def select(self, keep: np.ndarray) -> OpenLaneV2Index:
        """The frames where `keep` (F,) is true."""
        idx = np.flatnonzero(keep)
        lane_idx, l_counts = _ranges(self.frame_lanes, idx)
        point_idx, counts = _ranges(self.lane_start, lane_idx)
        e_idx, e_counts = _ranges(self.frame_edges, idx)
        return OpenLaneV2Index(
            root=self.root, cameras=self.cameras, keys=self.keys[idx], source_id=self.source_id[idx],
            images=self.images[idx], intrinsics=self.intrinsics[idx], cam_to_ego=self.cam_to_ego[idx],
            pose=self.pose[idx], points=self.points[point_idx],
            lane_start=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
            frame_lanes=np.concatenate([[0], np.cumsum(l_counts)]).astype(np.int64),
            edges=self.edges[e_idx], frame_edges=np.concatenate([[0], np.cumsum(e_counts)]).astype(np.int64),
            annotated=self.annotated[idx],
        )  # fmt: skip

    def read_images(self, i: int) -> list[np.ndarray]:
        """Frame i's camera images, (H_c, W_c, 3) uint8 RGB each, in `cameras` order; a missing or unreadable one
        raises OpenLaneV2Error naming its file, camera and frame."""
        images = []
        for cam, rel in zip(self.cameras, self.images[i], strict=True):
            if (img := cv2.imread(str(self.root / rel), cv2.IMREAD_COLOR)) is None:
                where = f"{self.root / rel}: image of camera {cam!r} (frame {'/'.join(self.keys[i])})"
                raise OpenLaneV2Error(f"{where} missing or unreadable")
            images.append(img[..., ::-1])  # BGR -> RGB
        return images

    def graph(self, i: int) -> LaneGraph:
        """Frame i's GT lanes (x, y with z) and successor edges, named `split/segment/timestamp`."""
        a, b = self.frame_lanes[i], self.frame_lanes[i + 1]
        name = "/".join(self.keys[i])
        if b == a:
            return LaneGraph(np.zeros((0, 2, 2), np.float32), name=name)
        starts = self.lane_start[a : b + 1]
        n = np.diff(starts)
        lanes = self.points[starts[0] : starts[-1]]
        if (n != n[0]).any():  # lanes of different lengths: resample all to the longest count
            from topogpt.data.scene.geometry import resample_polylines

            lanes = resample_polylines(lanes.astype(np.float64), starts - starts[0], int(n.max())).astype(np.float32)
        else:
            lanes = lanes.reshape(b - a, n[0], 3)
        e = self.edges[self.frame_edges[i] : self.frame_edges[i + 1]]
        return LaneGraph(lanes[..., :2], e, z=lanes[..., 2], name=name)


# ----------------------------------------------------------------------------------------- images
@dataclass(frozen=True)
class ImagePipeline:
    """TopoNet's image pipeline (module docstring), uint8 RGB out.

    Args:
        scale: one resize factor for every view (TopoNet 0.5; 0.25 recommended on one GPU; 1/8 on a CPU).
        crop_front: cut subset A's portrait front camera to TopoNet's rows (`cameras.front_crop_rows`,
            scaled to the stored image's height); False: no crop (subset B).
        pad_to: pad every view at the bottom / right to a common multiple of this.
        photometric: TopoNet's photometric distortion per view (training only).
    """

    scale: float = 0.5
    crop_front: bool = True
    pad_to: int = 32
    photometric: bool = False

    def __call__(
        self, images: list[np.ndarray], k: np.ndarray, rng: np.random.Generator | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """S RGB images (H_i, W_i, 3) and their K (S, 3, 3) -> (S, 3, H, W) uint8, new K, each view's (h, w)."""
        k = k.copy()
        out = []
        for i, img in enumerate(images):  # views differ in size (subset A's portrait front camera)
            if i == 0 and self.crop_front and img.shape[0] > img.shape[1]:
                top, bottom = front_crop_rows(img.shape[0])
                img = img[top:bottom]
                k[i, 1, 2] -= top
            if self.scale != 1.0:
                h, w = img.shape[:2]
                img = cv2.resize(img, (int(w * self.scale), int(h * self.scale)), interpolation=cv2.INTER_AREA)
                k[i, :2] *= self.scale
            if self.photometric and rng is not None:
                img = photometric_distortion(img, rng)
            out.append(img)
        hw = np.array([im.shape[:2] for im in out])
        ph, pw = (int(-(-x // self.pad_to) * self.pad_to) for x in hw.max(axis=0))
        canvas = np.zeros((len(out), 3, ph, pw), np.uint8)
        for i, img in enumerate(out):
            canvas[i, :, : img.shape[0], : img.shape[1]] = img.transpose(2, 0, 1)
        return canvas, k, hw


#: TopoNet's brightness shift, grey levels.
BRIGHTNESS_DELTA = 32.0


def photometric_distortion(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """TopoNet's `PhotoMetricDistortionMultiViewImage` on one uint8 RGB view, each step with p = 0.5:
    brightness +-32, contrast x[0.5, 1.5] (before or after the HSV steps), saturation x[0.5, 1.5], hue
    +-18 degrees, a random channel order."""
    x = img.astype(np.float32)
    if rng.random() < 0.5:
        x += rng.uniform(-BRIGHTNESS_DELTA, BRIGHTNESS_DELTA)
    contrast_first = rng.random() < 0.5
    if contrast_first and rng.random() < 0.5:
        x *= rng.uniform(0.5, 1.5)
    hsv = cv2.cvtColor(np.clip(x, 0, 255).astype(np.uint8), cv2.COLOR_RGB2HSV_FULL).astype(np.float32)
    if rng.random() < 0.5:
        hsv[..., 1] *= rng.uniform(0.5, 1.5)
    if rng.random() < 0.5:
        hsv[..., 0] = (hsv[..., 0] + rng.uniform(-18, 18) * 256 / 360) % 256
    x = cv2.cvtColor(np.clip(hsv, 0, 255).astype(np.uint8), cv2.COLOR_HSV2RGB_FULL).astype(np.float32)
    if not contrast_first and rng.random() < 0.5:
        x *= rng.uniform(0.5, 1.5)
    if rng.random() < 0.5:
        x = x[..., rng.permutation(3)]
    return np.clip(x, 0, 255).astype(np.uint8)


# ----------------------------------------------------------------------------------------- splits
def official_train(index: OpenLaneV2Index, subset: str) -> np.ndarray:
    """(F,) the training frames kept: all but the map-change logs."""
    return ~np.isin(index.source_id, MAP_CHANGE_LOGS[subset])


def geographic_split(
    index: OpenLaneV2Index, val_share: float = 0.2, region_size: float = 400.0, margin: float = 60.0, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """(train (F,), val (F,)) masks: regions of `region_size` metres of the city frame (by each frame's
    pose) go wholly to one side, by a seeded hash of the region; training frames within `margin` metres of
    any validation frame are dropped (so the roads of a validation frame's BEV box never appear in training)."""
    xy = index.pose[:, :2, 3]
    cell = np.floor(xy / region_size).astype(np.int64)
    h = np.array([zlib.crc32(np.array([seed, a, b], np.int64).tobytes()) for a, b in cell]) / 2**32
    val = h < val_share
    train = ~val
    if val.any() and train.any():
        d, _ = cKDTree(xy[val]).query(xy[train], distance_upper_bound=margin)
        near = np.isfinite(d)
        t = np.flatnonzero(train)
        train[t[near]] = False
    return train, val


# ---------------------------------------------------------------------------------------- dataset
class OpenLaneV2Dataset(torch.utils.data.Dataset):
    """Frames of an `OpenLaneV2Index`: {graph, images (S, 3, H, W) uint8, intrinsics (S, 3, 3),
    cam_to_ego (S, 4, 4), hw (S, 2)} after the image pipeline."""

    def __init__(self, index: OpenLaneV2Index, pipeline: ImagePipeline, seed: int = 0) -> None:
        self.index, self.pipeline, self.seed = index, pipeline, seed

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i: int) -> dict[str, Any]:
        ix = self.index
        images = ix.read_images(i)
        rng = np.random.default_rng([self.seed, zlib.crc32("/".join(ix.keys[i]).encode())])
        canvas, k, hw = self.pipeline(images, ix.intrinsics[i], rng)
        return {"graph": ix.graph(i), "images": canvas, "intrinsics": k, "cam_to_ego": ix.cam_to_ego[i], "hw": hw}


def concat(a: OpenLaneV2Index, b: OpenLaneV2Index) -> OpenLaneV2Index:
    """The frames of two indices of one root and subset, a's first."""
    shift = lambda x, y: np.concatenate([x, y[1:] + x[-1]])  # noqa: E731 - offset arrays
    return OpenLaneV2Index(
        root=a.root, cameras=a.cameras, keys=np.concatenate([a.keys, b.keys]),
        source_id=np.concatenate([a.source_id, b.source_id]), images=np.concatenate([a.images, b.images]),
        intrinsics=np.concatenate([a.intrinsics, b.intrinsics]),
        cam_to_ego=np.concatenate([a.cam_to_ego, b.cam_to_ego]),
        pose=np.concatenate([a.pose, b.pose]), points=np.concatenate([a.points, b.points]),
        lane_start=shift(a.lane_start, b.lane_start), frame_lanes=shift(a.frame_lanes, b.frame_lanes),
        edges=np.concatenate([a.edges, b.edges]), frame_edges=shift(a.frame_edges, b.frame_edges),
        annotated=np.concatenate([a.annotated, b.annotated]),
    )  # fmt: skip


# ------------------------------------------------------------------------------------- datamodule
EVAL_STAGES = ("validate", "test", "predict")
"""Lightning stages that read the validation split only (official splits)."""


class OpenLaneV2DataModule(L.LightningDataModule):
    """OpenLane-V2 camera frames in the batch contract (module docstring), for the PretrainModule (its GT
    maps) and the FinetuneModule alike.

    Args:
        root: the OpenLane-V2 root (`data_dict_subset_<X>_<split>.pkl` or `<split>/<segment>/info/*.json`).
        subset: "A" (7 Argoverse 2 cameras) or "B" (6 nuScenes cameras).
        split_mode: "official" (train without the map-change logs / val) or "geographic" (module docstring).
        train_split / val_split: the official split folders.
        image_scale: the image pipeline's one scale (TopoNet 0.5).
        batch_size, num_workers: of the loaders (Lightning's DistributedSampler shards frames across ranks).
        bev: the BEV box, raster size and point bins (linked to the model).
        tokenizer: the other `LaneTokenizer` keyword arguments.
        augment: global augmentation of training frames (moves lanes, raster and cameras together).
        degradation: condition degradation of training frames.
        photometric: TopoNet's photometric distortion of training views.
        val_share, region_size, region_margin: of the geographic split.
        seed: augmentation, photometric and split seed.
    """

    def __init__(
        self,
        root: str = "data/OpenLane-V2",
        subset: str = "A",
        split_mode: str = "official",
        train_split: str = "train",
        val_split: str = "val",
        image_scale: float = 0.5,
        batch_size: int = 8,
        num_workers: int = 2,
        bev: BEVGrid = PAPER_BEV,
        tokenizer: TokenizerConfig = TokenizerConfig(),  # noqa: B008 - frozen dataclass
        augment: GlobalAugment | None = GlobalAugment(),  # noqa: B008 - frozen dataclass, immutable
        degradation: ConditionDegradation | None = ConditionDegradation(),  # noqa: B008
        photometric: bool = True,
        val_share: float = 0.2,
        region_size: float = 400.0,
        region_margin: float = 60.0,
        seed: int = 0,
    ) -> None:
        super().__init__()
        if subset not in CAMERAS:
            raise ValueError(f"OpenLaneV2DataModule: subset must be 'A' or 'B', got {subset!r}")
        if split_mode not in ("official", "geographic"):
            raise ValueError(f"OpenLaneV2DataModule: split_mode must be 'official' or 'geographic', got {split_mode!r}")
        self.save_hyperparameters()
        self.bev = BEVGrid.coerce(bev)
        self.tokenizer = TokenizerConfig.coerce(tokenizer).build(self.bev)
        crop = subset == "A"
        self.train_pipeline = ImagePipeline(image_scale, crop, photometric=photometric)
        self.eval_pipeline = ImagePipeline(image_scale, crop)
        train = SampleBuilder(self.tokenizer, augment, degradation)  # graphs kept: the height head trains on their z
        self.train_collate = BatchCollator(train, seed)
        self.eval_collate = BatchCollator(SampleBuilder(self.tokenizer), seed)
        self.train_set: OpenLaneV2Dataset | None = None
        self.val_set: OpenLaneV2Dataset | None = None

    def setup(self, stage: str | None = None) -> None:
        h = self.hparams
        if self.val_set is not None and (self.train_set is not None or stage in EVAL_STAGES):
            return
        val = OpenLaneV2Index.read(h.root, h.subset, h.val_split)
        if h.split_mode == "official" and stage in EVAL_STAGES:  # a root may hold the validation frames only
            self.val_set = OpenLaneV2Dataset(val, self.eval_pipeline, h.seed)
            log.info("OpenLane-V2 %s: %d validation frames", h.subset, len(val))
            return
        train = OpenLaneV2Index.read(h.root, h.subset, h.train_split)
        if h.split_mode == "official":
            train = train.select(official_train(train, h.subset) & train.annotated)
        else:
            both = concat(train, val)
            both = both.select(official_train(both, h.subset) & both.annotated)
            t, v = geographic_split(both, h.val_share, h.region_size, h.region_margin, h.seed)
            if not t.any() or not v.any():
                raise ValueError(
                    f"OpenLaneV2DataModule: the geographic split of {h.root} (subset {h.subset}, {len(both)} frames) "
                    f"leaves {int(t.sum())} training and {int(v.sum())} validation frames: its regions of "
                    f"region_size={h.region_size} m fall {'all to training' if t.any() else 'all to validation'} "
                    f"(val_share {h.val_share}); a smaller region_size (or another seed) splits this data"
                )
            train, val = both.select(t), both.select(v)
        log.info(
            "OpenLane-V2 %s (%s): %d training and %d validation frames", h.subset, h.split_mode, len(train), len(val)
        )
        self.train_set = OpenLaneV2Dataset(train, self.train_pipeline, h.seed)
        self.val_set = OpenLaneV2Dataset(val, self.eval_pipeline, h.seed)

    def _loader(self, ds: OpenLaneV2Dataset, collate: BatchCollator, shuffle: bool) -> torch.utils.data.DataLoader:
        h = self.hparams
        # fork where the platform has it (the index was read before, and is shared, not copied): a library
        # that switched the global start method to spawn would make every worker re-import and re-pickle
        fork = h.num_workers > 0 and "fork" in mp.get_all_start_methods()
        before_forking_workers(h.num_workers)
        return torch.utils.data.DataLoader(
            ds, batch_size=h.batch_size, shuffle=shuffle, num_workers=h.num_workers, collate_fn=collate,
            persistent_workers=h.num_workers > 0, drop_last=shuffle, multiprocessing_context="fork" if fork else None,
        )  # fmt: skip

    def train_dataloader(self) -> torch.utils.data.DataLoader:
        return self._loader(self.train_set, self.train_collate, True)

    def val_dataloader(self) -> torch.utils.data.DataLoader:
        return self._loader(self.val_set, self.eval_collate, False)

    def predict_dataloader(self) -> torch.utils.data.DataLoader:
        return self._loader(self.val_set, self.eval_collate, False)

    def transfer_batch_to_device(self, batch: dict[str, Any], device: torch.device, dataloader_idx: int) -> Any:
        """Tensors move to the device; the LaneGraph list stays on the host."""
        return {k: (v.to(device, non_blocking=True) if torch.is_tensor(v) else v) for k, v in batch.items()}
