"""`python -m topogpt.data.openlanev2.export`: rendered frames in the OpenLane-V2 layout (frame JSONs, images,
data_dict, the devkit's collected pickles), read back by our own OpenLane-V2 readers."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest

from topogpt.data.cameras.render import RenderConfig
from topogpt.data.cameras.rig import GROUND_Z, CameraRig
from topogpt.data.openlanev2.export import ExportConfig, export, main, parse_config
from topogpt.evaluate import read_ground_truth

ROOT = Path(__file__).resolve().parents[3]
FRAME_KEYS = {"version", "segment_id", "meta_data", "timestamp", "sensor", "pose", "annotation"}


@pytest.fixture(scope="module", params=["A", "B"])
def exported(request, carla_small, tmp_path_factory):
    root = tmp_path_factory.mktemp(f"olv2_{request.param}")
    plain = RenderConfig(vehicles=(0, 0), white_balance=0.0)  # asphalt stays grey: lanes are found by colour
    cfg = ExportConfig(data_dir=str(carla_small), output_dir=str(root), subset=request.param, scale=0.1, limit=3,
                       frames_per_segment=2, render=plain)  # fmt: skip
    return request.param, root, export(cfg)


def test_the_layout_of_openlanev2(exported):
    subset, root, written = exported
    assert written == {"train": 3, "val": 3}
    data_dict = json.loads((root / f"data_dict_subset_{subset}.json").read_text())
    base = {"A": ("00000", "10000"), "B": ("01000", "11000")}[subset]
    assert (
        sorted(data_dict) == ["train", "val"]
        and min(data_dict["train"]) == base[0]
        and min(data_dict["val"]) == base[1]
    )
    assert [len(v) for v in data_dict["train"].values()] == [2, 1]  # two frames per segment
    digits = {"A": 18, "B": 16}[subset]
    for split, segments in data_dict.items():
        for segment, names in segments.items():
            for name in names:
                frame = json.loads((root / split / segment / "info" / name).read_text())
                assert set(frame) == FRAME_KEYS and frame["segment_id"] == segment
                assert len(str(frame["timestamp"])) == digits and name == f"{frame['timestamp']}.json"
                cams = list(frame["sensor"])
                assert cams[0] in ("ring_front_center", "CAM_FRONT") and len(cams) == {"A": 7, "B": 6}[subset]
                for cam, s in frame["sensor"].items():
                    img = cv2.imread(str(root / s["image_path"]))
                    assert img is not None and s["image_path"].startswith(f"{split}/{segment}/image/{cam}/")
                    k = np.array(s["intrinsic"]["K"])
                    assert 0 < k[0, 2] < img.shape[1] and 0 < k[1, 2] < img.shape[0]
                ann = frame["annotation"]
                lanes = ann["lane_centerline"]
                assert all(isinstance(lane["id"], str) for lane in lanes)
                pts = np.array([lane["points"] for lane in lanes])
                assert pts.shape[1:] == (201, 3) and np.allclose(pts[..., 2], GROUND_Z[f"openlanev2_{subset}"])
                assert np.array(ann["topology_lclc"]).shape == (len(lanes), len(lanes))


def test_collected_pickles_as_the_devkit_writes_them(exported):
    subset, root, _ = exported
    for split, k in (("train", 201), ("val", 11)):
        with open(root / f"data_dict_subset_{subset}_{split}.pkl", "rb") as f:
            frames = pickle.load(f)
        assert len(frames) == 3 and all(isinstance(key, tuple) and key[0] == split for key in frames)
        frame = next(iter(frames.values()))
        assert frame["pose"]["rotation"].dtype == np.float64
        cam = next(iter(frame["sensor"].values()))
        assert cam["intrinsic"]["K"].dtype == np.float64 and cam["extrinsic"]["rotation"].shape == (3, 3)
        lanes = frame["annotation"]["lane_centerline"]
        assert lanes[0]["points"].dtype == np.float32 and lanes[0]["points"].shape == (k, 3)
        assert frame["annotation"]["topology_lclc"].dtype == np.int8


def test_our_readers_take_the_export(exported):
    subset, root, _ = exported
    gt = read_ground_truth(root / "val")  # the evaluator's frame-JSON reader
    assert len(gt) == 3
    gt_pkl = read_ground_truth(root / f"data_dict_subset_{subset}_val.pkl")  # and its pickle reader
    assert set(gt) == set(gt_pkl)
    # the frame's calibration reads back into a rig whose projection puts GT lanes on the rendered road; the
    # same rig turned by 10 degrees (a calibration error) puts far fewer there
    turn = np.eye(4)
    turn[:2, :2] = [[np.cos(0.175), -np.sin(0.175)], [np.sin(0.175), np.cos(0.175)]]
    hits, wrong = [], []
    for info in sorted((root / "val").glob("*/info/*.json")):
        frame = json.loads(info.read_text())
        sizes = {c: cv2.imread(str(root / s["image_path"])).shape[:2] for c, s in frame["sensor"].items()}
        rig = CameraRig.from_openlanev2(
            frame["sensor"], hw=sizes, ground_z=GROUND_Z[f"openlanev2_{subset}"], name=str(info)
        )
        turned = CameraRig(rig.names, rig.hw, rig.intrinsics, turn @ rig.cam_to_ego, ground_z=rig.ground_z)
        pts = np.array([lane["points"][5:-5] for lane in frame["annotation"]["lane_centerline"]]).reshape(-1, 3)
        for r, out in ((rig, hits), (turned, wrong)):
            px, _, vis = r.project(pts)
            for c, s in enumerate(frame["sensor"].values()):
                img = cv2.imread(str(root / s["image_path"]))[..., ::-1].astype(float)
                u, v = np.round(px[c, vis[c]]).astype(int).T
                h, w = img.shape[:2]
                ok = (u >= 1) & (u < w - 1) & (v >= 1) & (v < h - 1)
                out.append(np.ptp(img[v[ok], u[ok]], axis=1) < 12)  # asphalt is grey (JPEG colour blur aside)
    hits, wrong = np.concatenate(hits), np.concatenate(wrong)
    assert len(hits) > 50 and hits.mean() > 0.7 and hits.mean() - wrong.mean() > 0.15, (hits.mean(), wrong.mean())


def test_command_line_and_config_errors(carla_small, tmp_path):
    out = main(["--data_dir", str(carla_small), "--output_dir", str(tmp_path / "o"), "--subset", "B", "--scale", "0.1",
                "--limit", "1", "--splits", '{"val": "validation"}'])  # fmt: skip
    assert out == {"val": 1} and (tmp_path / "o" / "data_dict_subset_B_val.pkl").exists()
    with pytest.raises(ValueError, match="subset must be"):
        ExportConfig(subset="C")
    with pytest.raises(ValueError, match="train / val / test"):
        ExportConfig(splits={"validation": "validation"})


@pytest.mark.parametrize("path", sorted((ROOT / "configs" / "export").glob("*.yaml")), ids=lambda p: p.stem)
def test_shipped_export_configs_parse(path):
    cfg = parse_config(["--config", str(path)])
    assert cfg.subset in path.stem and set(cfg.splits) == {"train", "val"}
    assert (ROOT / "configs" / "prepare" / "carla.yaml").exists()


def test_export_renders_the_maps_boundaries_and_infers_marks_once(carla_bounds, tmp_path, monkeypatch):
    import topogpt.data.openlanev2.export as ex

    seen, inferred = [], []
    real_render, real_infer = ex.render_frame, ex.infer_marks
    monkeypatch.setattr(
        ex, "render_frame", lambda scene, *a, **k: seen.append(scene.bounds) or real_render(scene, *a, **k)
    )
    import topogpt.data.cameras.render as render

    for module in (ex, render):  # the export's own call and any inside the renderer
        monkeypatch.setattr(module, "infer_marks", lambda *a, **k: inferred.append(1) or real_infer(*a, **k))
    cfg = ExportConfig(data_dir=str(carla_bounds), output_dir=str(tmp_path), subset="B", scale=0.1, limit=2,
                       splits={"val": "validation"}, render=RenderConfig(vehicles=(0, 0)))  # fmt: skip
    export(cfg)
    assert len(seen) == 2 and all(b for b in seen)  # the shards' boundaries reach the renderer
    assert {side for b in seen for _, side, _, _ in b} == {"left", "right"}
    assert len(inferred) == 2  # one mark inference per frame: drawn and annotated from the same marks
