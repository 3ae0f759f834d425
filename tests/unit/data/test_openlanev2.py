"""The OpenLane-V2 reader and DataModule on frames in the documented layout (our export: both subsets, string
ids, 201- and 11-point lanes, plus a test frame without annotation), bad inputs named by file and field, and the
same batch keys, shapes and dtypes as the CARLA DataModule with rendered cameras."""

from __future__ import annotations

import json
import pickle
import shutil

import numpy as np
import pytest
import torch

from topogpt.data.batches.datamodule import LaneGraphDataModule
from topogpt.data.cameras.render import RenderConfig
from topogpt.data.cameras.sensors import SensorConfig
from topogpt.data.openlanev2.datamodule import (
    MAP_CHANGE_LOGS,
    ImagePipeline,
    OpenLaneV2DataModule,
    OpenLaneV2Error,
    OpenLaneV2Index,
    geographic_split,
    official_train,
    photometric_distortion,
)
from topogpt.data.openlanev2.export import ExportConfig, export

SCALE = 0.125


@pytest.fixture(scope="module", params=["A", "B"])
def olv2(request, carla_small, tmp_path_factory):
    """An exported OpenLane-V2 root (train 4 frames, val 3), with one test frame without annotation."""
    subset = request.param
    root = tmp_path_factory.mktemp(f"olv2_{subset}")
    cfg = ExportConfig(data_dir=str(carla_small), output_dir=str(root), subset=subset, scale=SCALE, limit=4,
                       frames_per_segment=2, render=RenderConfig(vehicles=(0, 0)))  # fmt: skip
    export(cfg)
    for p in sorted((root / "val").glob("*/info/*.json"))[3:]:
        p.unlink()  # val: 3 frames
    (root / f"data_dict_subset_{subset}_val.pkl").unlink()  # read val from the frame JSONs
    # a test frame: the first val frame without its annotation
    src = sorted((root / "val").glob("*/info/*.json"))[0]
    frame = json.loads(src.read_text())
    frame.pop("annotation")
    seg = "20000" if subset == "A" else "21000"
    dst = root / "test" / seg / "info" / src.name
    dst.parent.mkdir(parents=True)
    for cam, s in frame["sensor"].items():
        img = root / s["image_path"]
        s["image_path"] = f"test/{seg}/image/{cam}/{img.name}"
        (root / s["image_path"]).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(img, root / s["image_path"])
    dst.write_text(json.dumps(frame))
    return subset, root


def test_index_reads_pickles_and_frame_files(olv2):
    subset, root = olv2
    train = OpenLaneV2Index.read(root, subset, "train")  # the collected pickle: 201-point lanes
    val = OpenLaneV2Index.read(root, subset, "val")  # frame JSONs: 201 points too (the pickle has 11)
    test = OpenLaneV2Index.read(root, subset, "test")
    assert len(train) == 4 and len(val) == 3 and len(test) == 1
    assert train.cameras[0] in ("ring_front_center", "CAM_FRONT") and train.images.dtype.kind == "U"
    g = train.graph(0)
    assert g.num_points == 201 and g.z is not None and g.num_lanes > 0
    np.testing.assert_allclose(g.z, -0.33 if subset == "A" else 0.0, atol=1e-4)
    assert test.annotated.tolist() == [False] and test.graph(0).num_lanes == 0
    # arrays, not per-frame objects (they fork into the workers)
    assert all(isinstance(getattr(train, k), np.ndarray) for k in ("keys", "images", "points", "intrinsics"))


def test_the_devkit_val_pickle_has_11_point_lanes(carla_small, tmp_path):
    export(ExportConfig(data_dir=str(carla_small), output_dir=str(tmp_path), subset="B", scale=0.1, limit=2,
                        splits={"val": "validation"}))  # fmt: skip
    assert OpenLaneV2Index.read(tmp_path, "B", "val").graph(0).num_points == 11


def test_batches_match_the_rendered_carla_batches(olv2, carla_small):
    subset, root = olv2
    dm = OpenLaneV2DataModule(root=str(root), subset=subset, image_scale=1.0, batch_size=2, num_workers=0)
    dm.setup("fit")
    carla = LaneGraphDataModule(data_dir=str(carla_small), num_workers=0, batch_size=2,
                                sensors=SensorConfig(rig=f"openlanev2_{subset}", scale=SCALE))  # fmt: skip
    carla.setup("fit")
    for ours, theirs in (
        (dm.train_dataloader(), carla.train_dataloader()),
        (dm.val_dataloader(), carla.val_dataloader()),
    ):
        a, b = next(iter(ours)), next(iter(theirs))
        assert set(a) == set(b)
        for key in ("images", "intrinsics", "cam_to_ego", "raster", "null_condition"):
            assert a[key].shape == b[key].shape and a[key].dtype == b[key].dtype, key
        assert a["tokens"].dtype == b["tokens"].dtype == torch.int64


def test_lanes_project_onto_the_road_in_augmented_batches(olv2):
    subset, root = olv2
    dm = OpenLaneV2DataModule(root=str(root), subset=subset, image_scale=1.0, batch_size=4, num_workers=0,
                              photometric=False)  # fmt: skip
    dm.train_collate.builder.keep_graphs = True
    dm.setup("fit")
    b = next(iter(dm.train_dataloader()))
    from topogpt.data.cameras.rig import CameraRig

    hits = []
    for i, g in enumerate(b["graph"]):
        rig = CameraRig(dm.train_set.index.cameras, dm.train_set[0]["hw"], b["intrinsics"][i].double().numpy(),
                        b["cam_to_ego"][i].double().numpy(), ground_z=-0.33 if subset == "A" else 0.0)  # fmt: skip
        pts = np.concatenate([g.lanes[:, 2:-2].reshape(-1, 2), g.z[:, 2:-2].reshape(-1, 1)], axis=1)
        px, _, vis = rig.project(pts)
        img = b["images"][i].numpy().astype(float)
        for c in range(rig.num_cameras):
            u, v = np.round(px[c, vis[c]]).astype(int).T
            ok = (u >= 1) & (u < rig.hw[c, 1] - 1) & (v >= 1) & (v < rig.hw[c, 0] - 1)
            rgb = img[c][:, v[ok], u[ok]].T
            hits.append(np.ptp(rgb, axis=1) < 20)
    hits = np.concatenate(hits)
    assert len(hits) > 50 and hits.mean() > 0.6  # JPEG at 1/8 scale blurs colour, the augmentation moved all


def test_splits(olv2):
    subset, root = olv2
    ix = OpenLaneV2Index.read(root, subset, "train")
    assert official_train(ix, subset).all()  # no map-change log among ours
    ix.source_id = np.array([MAP_CHANGE_LOGS[subset][0], *ix.source_id[1:]])
    assert official_train(ix, subset).tolist() == [False, True, True, True]
    train, val = geographic_split(ix, val_share=0.5, region_size=20.0, margin=5.0)
    assert not (train & val).any()
    if train.any() and val.any():
        d = np.linalg.norm(ix.pose[train, None, :2, 3] - ix.pose[None, val, :2, 3], axis=-1)
        assert d.min() > 5.0


def test_image_pipeline_crops_scales_and_pads_like_toponet():
    rng = np.random.default_rng(0)
    front = rng.integers(0, 255, (2048, 1550, 3), dtype=np.uint8)
    side = rng.integers(0, 255, (1550, 2048, 3), dtype=np.uint8)
    k = np.tile(np.array([[1776.0, 0, 778], [0, 1776, 1014], [0, 0, 1]]), (2, 1, 1))
    canvas, k2, hw = ImagePipeline(scale=0.5)([front, side], k)
    assert canvas.shape == (2, 3, 800, 1024) and hw.tolist() == [[775, 775], [775, 1024]]  # TopoNet #1
    np.testing.assert_allclose(k2[0], [[888, 0, 389], [0, 888, (1014 - 356) / 2], [0, 0, 1]])
    assert (canvas[0, :, 775:] == 0).all() and (canvas[0, :, :, 775:] == 0).all()
    out = photometric_distortion(side[:64, :64], np.random.default_rng(3))
    assert out.shape == (64, 64, 3) and out.dtype == np.uint8


def _frame_file(olv2):
    subset, root = olv2
    return subset, root, sorted((root / "val").glob("*/info/*.json"))[0]


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (lambda f: f["sensor"].pop(next(iter(f["sensor"]))), "camera .* missing"),
        (
            lambda f: next(iter(f["sensor"].values()))["extrinsic"].update(rotation=[[1, 0], [0, 1]]),
            "extrinsic.rotation: shape",
        ),
        (
            lambda f: next(iter(f["sensor"].values()))["intrinsic"]["K"][0].__setitem__(0, float("nan")),
            "intrinsic.K: not finite",
        ),
        (lambda f: f["annotation"].update(topology_lclc=[[0]]), "annotation.topology_lclc: shape"),
    ],
    ids=["missing-camera", "matrix-shape", "nan-K", "topology-size"],
)
def test_bad_frames_are_named_by_file_and_field(olv2, change, match):
    subset, root, path = _frame_file(olv2)
    good = path.read_text()
    frame = json.loads(good)
    change(frame)
    path.write_text(json.dumps(frame))
    try:
        with pytest.raises(OpenLaneV2Error, match=match) as e:
            OpenLaneV2Index.read(root, subset, "val")
        assert str(path) in str(e.value)
    finally:
        path.write_text(good)


def test_a_missing_image_is_named(olv2):
    subset, root, path = _frame_file(olv2)
    frame = json.loads(path.read_text())
    img = root / next(iter(frame["sensor"].values()))["image_path"]
    moved = img.with_suffix(".bak")
    img.rename(moved)
    try:
        dm = OpenLaneV2DataModule(root=str(root), subset=subset, num_workers=0, batch_size=1)
        dm.setup("fit")
        with pytest.raises(OpenLaneV2Error, match="missing or unreadable") as e:
            [dm.val_set[i] for i in range(len(dm.val_set))]
        assert str(img) in str(e.value)
    finally:
        moved.rename(img)


@pytest.mark.parametrize("olv2", ["A"], indirect=True)
def test_two_ranks_with_two_workers_read_disjoint_frames(olv2):
    # what Lightning does under DDP: a DistributedSampler per rank, then the rank's loader workers
    from torch.utils.data import DataLoader, DistributedSampler

    subset, root = olv2
    dm = OpenLaneV2DataModule(root=str(root), subset=subset, image_scale=1.0, batch_size=1, num_workers=2)
    dm.setup("fit")
    seen = []
    for rank in range(2):
        sampler = DistributedSampler(dm.train_set, num_replicas=2, rank=rank, shuffle=True, seed=0, drop_last=True)
        context = dm.train_dataloader().multiprocessing_context  # the module's loader settings, another sampler
        loader = DataLoader(dm.train_set, batch_size=1, sampler=sampler, num_workers=2, collate_fn=dm.train_collate,
                            multiprocessing_context=context)  # fmt: skip
        seen.append([sid for batch in loader for sid in batch["scene_id"]])
    assert len(seen[0]) == len(seen[1]) == len(dm.train_set) // 2
    assert not set(seen[0]) & set(seen[1])
    assert set(seen[0]) | set(seen[1]) == {"/".join(k) for k in dm.train_set.index.keys}


@pytest.mark.parametrize("olv2", ["B"], indirect=True)
def test_nan_in_k_of_a_collected_pickle_names_the_file_and_the_frame(olv2, tmp_path):
    """The devkit's collected pickle holds many frames: an error names the frame, not only the file."""
    subset, root, path = _frame_file(olv2)
    frame = json.loads(path.read_text())
    next(iter(frame["sensor"].values()))["intrinsic"]["K"][1][1] = float("nan")
    token = ("val", path.parent.parent.name, path.stem)
    pkl = tmp_path / f"data_dict_subset_{subset}_val.pkl"
    with pkl.open("wb") as f:
        pickle.dump({token: frame}, f)
    with pytest.raises(OpenLaneV2Error, match="intrinsic.K: not finite") as e:
        OpenLaneV2Index.read(tmp_path, subset, "val")
    assert str(pkl) in str(e.value) and repr(token) in str(e.value)


def test_the_old_import_path_of_the_datamodule_works():
    import topogpt.data.openlanev2 as package

    assert package.OpenLaneV2DataModule is OpenLaneV2DataModule
