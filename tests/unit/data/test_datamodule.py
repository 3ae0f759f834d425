from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from topogpt.data.batches.datamodule import CarlaDataModule, LaneGraphDataModule
from topogpt.data.maps.prepare import parse_config
from topogpt.data.scene.bev import BEVGrid

ROOT = Path(__file__).resolve().parents[3]


def _dm(root, **kw):
    data_dir = [str(r) for r in root] if isinstance(root, list) else str(root)
    return LaneGraphDataModule(data_dir=data_dir, num_workers=0, batch_size=8, **kw)


def test_batches_follow_the_contract(carla_small):
    dm = _dm(carla_small)
    dm.setup("fit")
    b = next(iter(dm.train_dataloader()))
    n = b["tokens"].shape[0]
    assert n == 8 and b["tokens"].dtype == torch.int64 and b["token_mask"].dtype == torch.bool
    assert b["raster"].shape == (n, 2, 160, 256) and b["raster"].dtype == torch.float32
    assert b["null_condition"].shape == (n,)
    assert (b["tokens"][:, 0] == dm.tokenizer.sos_id).all()
    assert (b["tokens"][~b["token_mask"]] == dm.tokenizer.pad_id).all()
    v = next(iter(dm.val_dataloader()))
    assert len(v["graph"]) == v["tokens"].shape[0] and not v["null_condition"].any()
    # Validation is neither augmented nor degraded: tokens are the plain encoding of the graphs.
    ids, mask = dm.tokenizer.encode_batch(v["graph"])
    assert torch.equal(v["tokens"], torch.from_numpy(ids)) and torch.equal(v["token_mask"], torch.from_numpy(mask))


def test_links_for_the_model(carla_small):
    dm = _dm(carla_small, bev=BEVGrid(n_bins_x=32, n_bins_y=16), tokenizer={"max_lanes": 50})
    assert dm.tokenizer.vocab_size == 4 + 32 * 16 and dm.tokenizer.max_length == 252
    assert dm.bev.raster_size == (160, 256) and dm.bev.point_grid == (32, 16) and dm.tokenizer.bev is dm.bev


def test_data_fraction_subsamples_training_only(carla_small):
    full, half = _dm(carla_small), _dm(carla_small, data_fraction=0.5)
    for dm in (full, half):
        dm.setup("fit")
    assert abs(len(half.train_set) - len(full.train_set) / 2) <= 1
    assert len(half.val_set) == len(full.val_set)
    with pytest.raises(ValueError, match="data_fraction"):
        _dm(carla_small, data_fraction=0.0)


def test_mixture_of_sources(carla_small):
    dm = _dm([str(carla_small), str(carla_small)], weights=[0.5, 0.5])
    dm.setup("fit")
    b = next(iter(dm.train_dataloader()))
    assert b["tokens"].shape[0] == 8
    with pytest.raises(ValueError, match="weights"):
        _dm([str(carla_small)], weights=[0.2, 0.8])


def test_mixture_of_splits_follows_the_weights(carla_small):
    """Two splits of one data_dir mixed 1 : 3 (Town01 = train, Town02 = validation in the fixture).

    Town01 holds the larger share of the scenes, so by size it would be drawn most; the weights turn that
    round. An epoch ends when a member runs out (litdata), after ~60 scenes here, so five seeds are pooled.
    """
    towns = []
    for seed in range(5):
        dm = _dm(carla_small, train_split=["train", "validation"], weights=[0.25, 0.75], seed=seed)
        dm.setup("fit")
        sizes = [len(d) for d in dm.train_set._datasets]
        assert sizes[0] > sizes[1]
        towns += [g.name.split("/")[0] for g in dm.train_set]
    n = len(towns)
    share = towns.count("carla_Town01") / n
    assert n > 250 and abs(share - 0.25) < 4 * (0.25 * 0.75 / n) ** 0.5, (n, share)
    # validation of a mixture of data_dirs covers every scene once, unweighted
    two = _dm([str(carla_small), str(carla_small)], weights=[0.9, 0.1])
    two.setup("validate")
    one = _dm(carla_small)
    one.setup("validate")
    assert sum(1 for _ in two.val_set) == 2 * sum(1 for _ in one.val_set)
    for bad in ([0.5], [0.5, -0.1], [0.0, 0.0]):
        with pytest.raises(ValueError, match="data_dir x train_split"):
            _dm(carla_small, train_split=["train", "validation"], weights=bad)


def test_ablation_switches_turn_augmentation_off(carla_small):
    dm = _dm(carla_small, augment=None, degradation=None)
    dm.setup("fit")
    b = next(iter(dm.train_dataloader()))
    assert not b["null_condition"].any()
    # Without augmentation the raster is exactly the full drawing of each target.
    toks = b["tokens"].numpy()
    assert b["raster"].abs().sum() > 0 and toks.shape[0] == 8


def test_missing_split_is_a_clear_error(tmp_path):
    dm = LaneGraphDataModule(data_dir=str(tmp_path / "nowhere"), prepare_config=None)
    with pytest.raises(FileNotFoundError, match=r"no prepared split\(s\) 'train'"):
        dm.prepare_data()
    with pytest.raises(FileNotFoundError, match="has no index.json"):
        dm.setup("fit")


def test_prepared_dir_without_the_split_is_a_clear_error(carla_small):
    """A data_dir prepared with other splits is named, never prepared over."""
    dm = CarlaDataModule(data_dir=str(carla_small), train_split=["train", "suburbs"])
    with pytest.raises(FileNotFoundError, match=r"prepared with splits \['highway', 'train', 'validation'\]"):
        dm.prepare_data()


def test_bev_ranges_must_agree(carla_small):
    """Raster and tokenizer share one BEV range, and it is the range the data was cut at (stats.json)."""
    half = {"x_range": [-26.0, 26.0], "y_range": [-16.0, 16.0]}
    dm = _dm(carla_small, bev=BEVGrid(**half, raster_size=(80, 128)))
    assert dm.bev.raster_size == (80, 128) and dm.tokenizer.bev is dm.bev
    assert (dm.tokenizer.bev.x_range, dm.tokenizer.bev.y_range) == ((-26.0, 26.0), (-16.0, 16.0))
    with pytest.raises(
        ValueError,
        match=r"stats.json config.scene x_range=\[-52.0, 52.0\].*but the BEV grid is x_range=\[-26.0, 26.0\]",
    ):
        dm.setup("fit")


def test_augmentation_is_a_function_of_the_batch_not_of_the_worker(carla_small):
    def batches(workers, seed=3):
        dm = LaneGraphDataModule(data_dir=str(carla_small), num_workers=workers, batch_size=8, seed=seed)
        dm.setup("fit")
        return [b["raster"] for _, b in zip(range(2), dm.train_dataloader(), strict=False)]

    a, b, c = batches(0), batches(1), batches(0, seed=4)
    assert all(torch.equal(x, y) for x, y in zip(a, b, strict=False))
    assert not torch.equal(a[0], c[0])


def test_carla_module_defaults():
    dm = CarlaDataModule()
    assert dm.hparams.prepare_config == "configs/prepare/carla.yaml" and dm.data_dirs == ["data/carla"]
    assert np.isclose(dm.train_collate.builder.augment.max_rotation, np.deg2rad(15))


def test_carla_half_prepares_at_half_the_box(tmp_path, monkeypatch):
    """The CPU main job's data (configs/data/carla_half.yaml): half the paper's range on each axis.

    `CarlaDataModule` prepares with configs/prepare/carla.yaml and its own box and lane cap as overrides.
    """
    init = yaml.safe_load((ROOT / "configs" / "data" / "carla_half.yaml").read_text())["init_args"]
    bev = BEVGrid(**yaml.safe_load((ROOT / "configs" / "data" / init["bev"]).read_text()))  # the box's fragment
    init["tokenizer"] = yaml.safe_load(
        (ROOT / "configs" / "data" / init["tokenizer"]).read_text()
    )  # and the tokenizer's
    assert (bev.x_range, bev.y_range, bev.raster_size) == ((-26.0, 26.0), (-16.0, 16.0), (80, 128))
    calls = []
    monkeypatch.setattr("topogpt.data.maps.prepare.main", lambda argv, bev=None: calls.append((argv, bev)))
    monkeypatch.chdir(ROOT)  # prepare_config is relative to the repository root
    dm = CarlaDataModule(data_dir=str(tmp_path / "carla_half"), bev=bev, tokenizer=init["tokenizer"])
    dm.prepare_data()
    ((argv, given),) = calls
    assert argv[:2] == ["--config", "configs/prepare/carla.yaml"] and given is dm.bev  # the box as an object
    cfg = parse_config(argv, bev=given)
    assert cfg.source == "carla" and cfg.output_dir == str(tmp_path / "carla_half") and cfg.scene.k == 20
    assert (cfg.scene.x_range, cfg.scene.y_range) == ((-26.0, 26.0), (-16.0, 16.0))
    assert cfg.scene.max_lanes == init["tokenizer"]["max_lanes"] == 60


def test_a_shipped_prepare_config_resolves_from_another_working_directory(tmp_path, monkeypatch):
    """`prepare_config: configs/prepare/carla.yaml` names the checkout's file when the run's working directory is
    elsewhere (scripts/whole_path.sh with TOPOGPT_WORK); a file of that name in the working directory wins."""
    from topogpt.data.batches.datamodule import CHECKOUT, shipped_path

    monkeypatch.chdir(tmp_path)
    assert shipped_path("configs/prepare/carla.yaml") == CHECKOUT / "configs/prepare/carla.yaml"
    (tmp_path / "configs/prepare").mkdir(parents=True)
    (tmp_path / "configs/prepare/carla.yaml").write_text("source: carla\n")
    assert shipped_path("configs/prepare/carla.yaml") == Path("configs/prepare/carla.yaml")
    assert shipped_path("mine.yaml") == Path("mine.yaml")  # neither here nor there: as given (refused by prepare)
