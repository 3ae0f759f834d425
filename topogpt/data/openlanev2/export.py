"""Export rendered camera frames of a prepared map dataset in the OpenLane-V2 layout.

    python -m topogpt.data.openlanev2.export --config configs/export/carla_A.yaml [--limit 64]

Writes, for the subset's camera rig (`A`: the 7 Argoverse 2 cameras, `B`: the 6 nuScenes ones):

    <output_dir>/
      <split>/<segment_id>/image/<camera>/<timestamp>.jpg     every camera's rendered view
      <split>/<segment_id>/info/<timestamp>.json              one frame: sensor, pose, annotation
      data_dict_subset_<X>.json                              split -> segment -> ["<timestamp>.json", ...]
      data_dict_subset_<X>_<split>.pkl                        the devkit's collected frames

The frame JSON has the keys of OpenLane-V2 v2.x: `version`, `segment_id`, `meta_data` {source, source_id},
`timestamp`, `sensor` {camera: {image_path (relative to the root), extrinsic {rotation, translation} (camera
-> ego), intrinsic {K, distortion}}}, `pose` {rotation, translation} (ego -> map frame), `annotation`
{lane_centerline [{id (a string), points (201, 3), is_intersection_or_connector}], traffic_element [],
topology_lclc (n, n), topology_lcte (n, 0)}. Lane z is the road plane (subset A: -0.33 m, B: 0). The pickles
hold what the devkit's `collect` writes: frames keyed by (split, segment_id, timestamp), arrays float64
(pose, K, extrinsics) and float32 lane points, subsampled to 11 points (`point_interval` 20) outside train,
topology int8.

Segments: consecutive scenes of one map, `frames_per_segment` each; timestamps advance 0.5 s per frame
(subset A in nanoseconds, B in microseconds, as the originals). Each frame's rig is jittered with its own
seed and rendered with `topogpt.data.cameras.render`, so the export is deterministic.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from topogpt.data.batches.dataset import LaneGraphDataset, require_prepared
from topogpt.data.cameras.render import RenderConfig, RoadScene, infer_marks, render_frame
from topogpt.data.cameras.rig import GROUND_Z, camera_rig
from topogpt.data.cameras.sensors import graph_and_bounds
from topogpt.data.maps.shards import atomic_pickle
from topogpt.data.scene.geometry import resample_lanes

log = logging.getLogger(__name__)

#: First segment id of each (subset, split), as OpenLane-V2 numbers them.
SEGMENT_BASE = {("A", "train"): 0, ("A", "val"): 10000, ("A", "test"): 20000,
                ("B", "train"): 1000, ("B", "val"): 11000, ("B", "test"): 21000}  # fmt: skip
#: First timestamp and the 0.5 s step (A: nanoseconds, 18 digits; B: microseconds, 16 digits).
TIMESTAMP = {"A": (315967376899927209, 500_000_000), "B": (1533151603512404, 500_000)}
RAW_POINTS = 201


@dataclass
class ExportConfig:
    """What to export.

    Args:
        data_dir: a prepared dataset (`python -m topogpt.data.maps.prepare`).
        output_dir: the OpenLane-V2 root to write.
        subset: "A" (rig `openlanev2_A`) or "B" (`openlanev2_B`).
        splits: OpenLane-V2 split -> prepared split folder, e.g. {"train": "train", "val": "validation"}.
        scale: image scale of the rig (1.0: the native 2048 x 1550 / 1600 x 900 images).
        limit: at most this many frames per split (None: all).
        frames_per_segment: frames of one segment (consecutive scenes of one map).
        jpeg_quality: 0..100.
        seed: rendering and jitter seed.
        render: rendering options.
    """

    data_dir: str = "data/carla_half"
    output_dir: str = "data/openlanev2_carla"
    subset: str = "A"
    splits: dict[str, str] = field(default_factory=lambda: {"train": "train", "val": "validation"})
    scale: float = 0.5
    limit: int | None = None
    frames_per_segment: int = 32
    jpeg_quality: int = 92
    seed: int = 0
    render: RenderConfig = field(default_factory=RenderConfig)

    def __post_init__(self) -> None:
        if self.subset not in ("A", "B"):
            raise ValueError(f"ExportConfig: subset must be 'A' or 'B', got {self.subset!r}")
        bad = [s for s in self.splits if s not in ("train", "val", "test")]
        if bad:
            raise ValueError(f"ExportConfig: OpenLane-V2 splits are train / val / test, got {bad}")
        if self.frames_per_segment < 1 or not self.scale > 0:
            raise ValueError("ExportConfig: frames_per_segment must be >= 1 and scale > 0")


def _rotation_z(heading: float) -> np.ndarray:
    c, s = np.cos(heading), np.sin(heading)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def frame_annotation(lanes: np.ndarray, edges: np.ndarray, junction: np.ndarray, ground_z: float) -> dict[str, Any]:
    """The `annotation` of a frame: lanes resampled to 201 points at the road height, string ids."""
    m = len(lanes)
    pts = resample_lanes(np.asarray(lanes, np.float64), RAW_POINTS) if m else np.zeros((0, RAW_POINTS, 2))
    pts = np.concatenate([pts, np.full((m, RAW_POINTS, 1), ground_z)], axis=-1)
    topo = np.zeros((m, m), np.int64)
    if len(edges):
        topo[edges[:, 0], edges[:, 1]] = 1
    return {
        "lane_centerline": [
            {"id": f"{i:04d}", "points": pts[i].round(4).tolist(), "is_intersection_or_connector": bool(junction[i])}
            for i in range(m)
        ],
        "traffic_element": [],
        "topology_lclc": topo.tolist(),
        "topology_lcte": [[] for _ in range(m)],
    }


def collected(frame: dict[str, Any], point_interval: int) -> dict[str, Any]:
    """A frame as the devkit's `collect` stores it: float64 pose / camera arrays, float32 lane points
    subsampled by `point_interval`, int8 topology."""
    out = dict(frame)
    out["pose"] = {k: np.asarray(v, np.float64) for k, v in frame["pose"].items()}
    out["sensor"] = {
        cam: {
            "image_path": s["image_path"],
            "extrinsic": {k: np.asarray(v, np.float64) for k, v in s["extrinsic"].items()},
            "intrinsic": {k: np.asarray(v, np.float64) for k, v in s["intrinsic"].items()},
        }
        for cam, s in frame["sensor"].items()
    }
    ann = frame["annotation"]
    m = len(ann["lane_centerline"])
    out["annotation"] = {
        "lane_centerline": [
            {**lane, "points": np.asarray(lane["points"], np.float32)[::point_interval]}
            for lane in ann["lane_centerline"]
        ],
        "traffic_element": [],
        "topology_lclc": np.asarray(ann["topology_lclc"], np.int8).reshape(m, m),
        "topology_lcte": np.zeros((m, 0), np.int8),
    }
    return out


def check_prepared(cfg: ExportConfig) -> None:
    """Refuse, before anything is written and with the command that prepares it, a `data_dir` whose splits are not
    prepared scene shards."""
    require_prepared(
        [Path(cfg.data_dir) / f for f in cfg.splits.values()],
        f"export: data_dir {cfg.data_dir}",
        "Prepare the dataset first: a DataModule prepares its data_dir on first use (the main job, "
        "`python cli.py fit --config configs/pretrain/carla_tiny.yaml`, prepares data/carla_half), or run "
        "`python -m topogpt.data.maps.prepare --config configs/prepare/carla.yaml` for data/carla",
    )


def export(cfg: ExportConfig) -> dict[str, int]:
    """Write the OpenLane-V2 layout (module docstring); returns frames written per split."""
    root = Path(cfg.output_dir)
    preset = f"openlanev2_{cfg.subset}"
    rig = camera_rig(preset, cfg.scale)
    ground_z = GROUND_Z[preset]
    t0, dt = TIMESTAMP[cfg.subset]
    data_dict: dict[str, dict[str, list[str]]] = {}
    written: dict[str, int] = {}
    params = [cv2.IMWRITE_JPEG_QUALITY, int(cfg.jpeg_quality)]
    check_prepared(cfg)
    for split, folder in cfg.splits.items():
        ds = LaneGraphDataset(Path(cfg.data_dir) / folder, as_graph=False)
        n = len(ds) if cfg.limit is None else min(len(ds), cfg.limit)
        frames: dict[tuple[str, str, str], dict[str, Any]] = {}
        seg = SEGMENT_BASE[(cfg.subset, split)] - 1
        count = 0
        prev_map = None
        for i in tqdm(range(n), desc=f"export {split}", unit="frame"):
            rec = ds[i]
            g, bounds = graph_and_bounds(rec)  # the map's lane boundaries where the shards keep them
            scene = RoadScene(g.lanes, g.edges, bounds=bounds)
            marks = infer_marks(scene, cfg.render)  # the marks drawn, and the annotation's junction flags
            if rec["map"] != prev_map or count == cfg.frames_per_segment:
                seg, count, prev_map = seg + 1, 0, rec["map"]
            segment = f"{seg:05d}"
            ts = str(t0 + dt * (i + 1))
            frame_rig = rig.jittered(np.random.default_rng([cfg.seed, 1, i]))
            images = render_frame(scene, frame_rig, cfg.render, np.random.default_rng([cfg.seed, 2, i]), marks=marks)
            sensor = frame_rig.to_openlanev2()
            for c, cam in enumerate(frame_rig.names):
                rel = f"{split}/{segment}/image/{cam}/{ts}.jpg"
                path = root / rel
                path.parent.mkdir(parents=True, exist_ok=True)
                h, w = (int(x) for x in frame_rig.hw[c])
                if not cv2.imwrite(str(path), np.ascontiguousarray(images[c, :h, :w, ::-1]), params):
                    raise OSError(f"export: could not write {path}")
                sensor[cam] = {"image_path": rel, **sensor[cam]}
            x, y, heading = (float(v) for v in rec["pose"])
            junction = marks.junction
            frame = {
                "version": "v2.2.1",
                "segment_id": segment,
                "meta_data": {"source": f"topogpt-render/{rec['source']}", "source_id": rec["map"]},
                "timestamp": int(ts),
                "sensor": sensor,
                "pose": {"rotation": _rotation_z(heading).tolist(), "translation": [x, y, 0.0]},
                "annotation": frame_annotation(g.lanes, g.edges, junction, ground_z),
            }
            info = root / split / segment / "info" / f"{ts}.json"
            info.parent.mkdir(parents=True, exist_ok=True)
            info.write_text(json.dumps(frame))
            data_dict.setdefault(split, {}).setdefault(segment, []).append(f"{ts}.json")
            frames[(split, segment, ts)] = collected(frame, 1 if split == "train" else 20)
            count += 1
        atomic_pickle(frames, root / f"data_dict_subset_{cfg.subset}_{split}.pkl")
        written[split] = len(frames)
        log.info("export: %s: %d frames in %d segments", split, len(frames), len(data_dict.get(split, {})))
    (root / f"data_dict_subset_{cfg.subset}.json").write_text(json.dumps(data_dict, indent=1))
    return written


def parse_config(args: list[str] | None = None) -> ExportConfig:
    """ExportConfig from command-line arguments (`--config file.yaml`, then dotted overrides)."""
    from jsonargparse import ActionConfigFile, ArgumentParser

    parser = ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", action=ActionConfigFile)
    parser.add_class_arguments(ExportConfig, nested_key=None, as_group=False)
    d = parser.parse_args(args).as_dict()
    d.pop("config", None)
    d["render"] = RenderConfig(
        **{k: tuple(v) if isinstance(v, list) else v for k, v in (d.get("render") or {}).items()}
    )
    return ExportConfig(**d)


def main(args: list[str] | None = None) -> dict[str, int]:
    """Command line: `python -m topogpt.data.openlanev2.export --config configs/export/carla_A.yaml`."""
    cfg = parse_config(args)
    out = export(cfg)
    print(json.dumps({"output_dir": cfg.output_dir, "frames": out}))
    return out


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    main()
