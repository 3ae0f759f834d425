"""Camera batches of a map-only DataModule: rendered rigs in the batch contract, moved with the global
augmentation so that GT lanes projected with the moved rig land on the rendered road, in every worker."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from topogpt.data.batches.augment import GlobalAugment
from topogpt.data.batches.datamodule import LaneGraphDataModule
from topogpt.data.batches.pipeline import SampleBuilder
from topogpt.data.cameras.render import RenderConfig
from topogpt.data.cameras.rig import camera_rig
from topogpt.data.cameras.sensors import CameraRenderer, SensorConfig, move_rigs, rig_of
from topogpt.data.scene.bev import PAPER_BEV
from topogpt.data.scene.lane_graph import LaneGraph
from topogpt.data.scene.tokenizer import LaneTokenizer

PLAIN = RenderConfig(vehicles=(0, 0), brightness=0.0, exposure=0.0, white_balance=0.0, noise=0.0)


def road(y: float, x0: float = -45.0, x1: float = 45.0) -> np.ndarray:
    x = np.linspace(x0, x1, 20)
    return np.stack([x, np.full(20, y)], axis=1)


def scenes() -> list[LaneGraph]:
    a = LaneGraph(np.stack([road(0.0), road(3.5), road(-3.5)[::-1]]).astype(np.float32), name="straight")
    bend = np.stack([np.linspace(0, 40, 20), 0.01 * np.linspace(0, 40, 20) ** 2 - 6], axis=1)
    b = LaneGraph(np.stack([bend, bend + [0, 3.5], road(-20.0, -40, 40)]).astype(np.float32), name="bend")
    return [a, b]


def on_road(images, sensors, graphs, names, ground_z) -> float:
    """Share of the visible inner GT lane points whose pixel shows asphalt (grey) rather than off-road ground."""
    hits = []
    for i, g in enumerate(graphs):
        rig = rig_of(sensors, i, names, ground_z)
        pts = g.lanes[:, 1:-1].reshape(-1, 2).astype(np.float64)  # the ends sit on the road's edge
        px, _, vis = rig.project(np.concatenate([pts, np.full((len(pts), 1), ground_z)], axis=1))
        for cam in range(rig.num_cameras):
            u, v = np.round(px[cam, vis[cam]]).astype(int).T
            h, w = rig.hw[cam]
            ok = (u >= 1) & (u < w - 1) & (v >= 1) & (v < h - 1)
            rgb = images[i, cam, :, v[ok], u[ok]].astype(float)  # (P, 3)
            hits.append(np.ptp(rgb, axis=1) < 4)  # asphalt is grey; every off-road colour is not
    hits = np.concatenate(hits)
    assert len(hits) > 100
    return float(hits.mean())


@pytest.mark.parametrize("mirror", [False, True])
def test_augmented_lanes_land_on_the_rendered_road(mirror):
    tok = LaneTokenizer(PAPER_BEV)
    sensors = CameraRenderer(SensorConfig(render=PLAIN), PAPER_BEV)
    aug = GlobalAugment(p_mirror=1.0 if mirror else 0.0, max_rotation=np.deg2rad(15), max_translation=(4.0, 2.0))
    builder = SampleBuilder(tok, aug, None, sensors=sensors)
    out = builder(scenes(), np.random.default_rng(1))
    assert out["images"].shape == (2, 7, 3, 224, 256) and out["images"].dtype == np.uint8  # front cropped
    assert out["intrinsics"].shape == (2, 7, 3, 3) and out["cam_to_ego"].shape == (2, 7, 4, 4)
    moved = {
        "intrinsics": out["intrinsics"].astype(np.float64),
        "cam_to_ego": out["cam_to_ego"].astype(np.float64),
        "hw": np.broadcast_to(sensors.rig.hw, (2, 7, 2)),
    }
    names, gz = sensors.rig.names, sensors.rig.ground_z
    assert on_road(out["images"], moved, out["graph"], names, gz) > 0.97
    # the un-moved rig does not fit the augmented lanes
    still = {**moved, "cam_to_ego": np.broadcast_to(sensors.rig.cam_to_ego, (2, 7, 4, 4))}
    still["intrinsics"] = np.broadcast_to(sensors.rig.intrinsics, (2, 7, 3, 3))
    assert on_road(out["images"], still, out["graph"], names, gz) < 0.9


def test_cameras_do_not_change_the_rest_of_the_batch():
    tok = LaneTokenizer(PAPER_BEV)
    plain = SampleBuilder(tok, GlobalAugment(), None)
    cams = SampleBuilder(
        tok, GlobalAugment(), None, sensors=CameraRenderer(SensorConfig(rig="openlanev2_B"), PAPER_BEV)
    )
    a, b = plain(scenes(), np.random.default_rng(3)), cams(scenes(), np.random.default_rng(3))
    np.testing.assert_array_equal(a["tokens"], b["tokens"])
    np.testing.assert_array_equal(a["raster"], b["raster"])
    assert "images" not in a and b["images"].shape == (2, 6, 3, 128, 224)


def test_mirror_keeps_the_rig_proper_and_flips_views():
    sensors = CameraRenderer(SensorConfig(render=PLAIN, jitter=False), PAPER_BEV)
    cams = sensors(scenes()[:1], np.random.default_rng(0))
    moved = move_rigs(cams, np.array([True]), np.zeros(1), np.zeros((1, 2)))
    rig = rig_of(moved, 0, sensors.rig.names, sensors.rig.ground_z)  # validates: proper rotations
    np.testing.assert_array_equal(moved["images"][0, 1, :194, :256], cams["images"][0, 1, :194, ::-1][:, -256:])
    assert sensors.rig.hw[0].tolist() == [194, 194]  # TopoNet's crop of the portrait front camera
    # a point and its mirror image land on mirrored pixels
    p = np.array([[12.0, 4.0, rig.ground_z]])
    before, _, _ = sensors.rig.project(p)
    after, _, _ = rig.project(p * [1, -1, 1])
    w = sensors.rig.hw[:, 1]
    ok = np.isfinite(before[:, 0, 0])
    np.testing.assert_allclose(after[ok, 0, 0], (w - 1 - before[:, 0, 0])[ok], atol=1e-9)
    np.testing.assert_allclose(after[ok, 0, 1], before[ok, 0, 1], atol=1e-9)


def test_datamodule_yields_camera_batches(carla_small, caplog):
    dm = LaneGraphDataModule(
        data_dir=str(carla_small), num_workers=0, batch_size=2, sensors=SensorConfig(rig="openlanev2_B", scale=0.1)
    )
    with caplog.at_level("WARNING", logger="topogpt.data.batches.datamodule"):
        dm.setup("fit")
    # carla_small keeps no boundaries: rendering falls back to offset centerlines, and says so once
    assert sum("prepared without lane boundaries" in r.getMessage() for r in caplog.records) == 1
    b = next(iter(dm.train_dataloader()))
    v = next(iter(dm.val_dataloader()))
    for batch in (b, v):
        assert batch["images"].shape == (2, 6, 3, 96, 160) and batch["images"].dtype == torch.uint8
        assert batch["intrinsics"].dtype == torch.float32 and batch["cam_to_ego"].shape == (2, 6, 4, 4)
        assert batch["raster"].shape[0] == 2 and batch["tokens"].shape[0] == 2
    assert dm.sensors.rig.num_cameras == 6
    with pytest.raises(ValueError, match="unknown rig"):
        SensorConfig(rig="openlanev2_C")
    assert camera_rig("openlanev2_B", 0.1).padded_hw(32) == (96, 160)


def test_rendering_reads_the_map_boundaries_from_the_shards(carla_bounds, caplog):
    from litdata import StreamingDataset

    from topogpt.data.cameras.render import infer_marks
    from topogpt.data.cameras.sensors import graph_and_bounds, record_bounds

    rec = StreamingDataset(str(carla_bounds / "validation"))[0]
    g, bounds = graph_and_bounds(rec)
    assert bounds and {b[1] for b in bounds} == {"left", "right"}
    lanes = {b[2] for b in bounds}
    assert lanes <= set(range(g.num_lanes)) and len(lanes) >= g.num_lanes // 2  # parts belong to scene lanes
    from topogpt.data.cameras.render import RoadScene

    marks = infer_marks(RoadScene(g.lanes, g.edges, bounds=bounds), RenderConfig())
    assert len(marks.points) and (marks.cls > 0).any()
    # a record without boundaries falls back to offset centerlines
    assert record_bounds({k: v for k, v in rec.items() if not k.startswith(("left_", "right_"))}) is None
    dm = LaneGraphDataModule(data_dir=str(carla_bounds), train_split="validation", num_workers=0, batch_size=2,
                             sensors=SensorConfig(rig="openlanev2_B", scale=0.1))  # fmt: skip
    with caplog.at_level("WARNING", logger="topogpt.data.batches.datamodule"):
        dm.setup("fit")
    assert not any("without lane boundaries" in r.getMessage() for r in caplog.records)
    b = next(iter(dm.train_dataloader()))
    assert b["images"].shape == (2, 6, 3, 96, 160) and len(b["scene_id"]) == 2
