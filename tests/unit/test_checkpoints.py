"""topogpt.checkpoints: weights_only loading with errors that name the file, and the model comparison."""

import os
from pathlib import Path

import pytest
import torch

from topogpt.checkpoints import (
    CheckpointError,
    check_model_matches,
    hparam_mismatches,
    load_checkpoint,
    shape_mismatches,
)

LEGACY = Path(__file__).resolve().parents[1] / "fixtures" / "legacy" / "main_job_small.ckpt"


class MakesMarker:
    """Unpickling this runs `touch <marker>` (what a malicious checkpoint does)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def malicious_checkpoint(path, marker):
    torch.save({"state_dict": {}, "hyper_parameters": {"x": MakesMarker(marker)}}, path)
    return path


def test_a_real_checkpoint_loads_with_weights_only():
    ckpt = load_checkpoint(LEGACY)
    assert {"state_dict", "hyper_parameters", "optimizer_states"} <= set(ckpt)
    assert ckpt["hyper_parameters"]["_class_path"] == "topogpt.lightning.pretrain.PretrainModule"


@pytest.mark.parametrize("force_unsafe", [False, True], ids=["default", "TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD"])
def test_a_checkpoint_that_would_run_code_is_refused(tmp_path, monkeypatch, force_unsafe):
    if force_unsafe:  # turns torch.load(weights_only=None), Lightning's call, into a full unpickling
        monkeypatch.setenv("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", "1")
    marker = tmp_path / "marker"
    path = malicious_checkpoint(tmp_path / "evil.ckpt", marker)
    with pytest.raises(CheckpointError, match=r"evil\.ckpt: refused to load: its pickle needs posix\.system"):
        load_checkpoint(path)
    assert not marker.exists()


@pytest.mark.parametrize(
    "content",
    [b"epoch: 3\nthis is not a checkpoint\n", b"", "truncated"],
    ids=["text", "empty", "truncated"],
)
def test_an_unreadable_file_is_named(tmp_path, content):
    path = tmp_path / "x.ckpt"
    if content == "truncated":
        content = LEGACY.read_bytes()[: LEGACY.stat().st_size // 2]
    path.write_bytes(content)
    with pytest.raises(CheckpointError, match=rf"{path}: not a readable PyTorch checkpoint \({len(content)} bytes"):
        load_checkpoint(path)


def test_missing_file_and_not_a_dict(tmp_path):
    with pytest.raises(CheckpointError, match="nope.ckpt: no such checkpoint file"):
        load_checkpoint(tmp_path / "nope.ckpt")
    torch.save([torch.zeros(2)], tmp_path / "list.ckpt")
    with pytest.raises(CheckpointError, match=r"list\.ckpt: not a Lightning checkpoint \(holds a list"):
        load_checkpoint(tmp_path / "list.ckpt")


def _hp(**config):
    base = {"name": "a", "n_layer": 2, "n_embd": 32, "n_head": 2, "attention_kernel": "math"}
    return {
        "_class_path": "topogpt.lightning.pretrain.PretrainModule",
        "preset": "topogpt-debug",
        "config": {**base, **config},
        "point_heads": None,
        "bev": {"x_range": (-26.0, 26.0), "raster_size": (80, 128)},
        "tokenizer": {"max_lanes": 60},
        "eval_every_n_epochs": 1,
    }


def test_hparam_mismatches_name_each_field_and_both_values():
    have = _hp()
    want = _hp(n_embd=64, name="b", attention_kernel="auto")  # the label and the kernel do not count
    want["bev"] = {"x_range": [-26.0, 26.0], "raster_size": [160, 256]}  # lists and tuples compare equal
    want["point_heads"] = {"pointer_dim": 32}
    want["eval_every_n_epochs"] = 5  # not architecture
    assert hparam_mismatches(have, want) == [
        "config.n_embd: checkpoint 32, command line 64",
        "point_heads: checkpoint None, command line {'pointer_dim': 32}",
        "bev.raster_size: checkpoint [80, 128], command line [160, 256]",
    ]
    assert hparam_mismatches(have, _hp()) == []
    other = {**_hp(), "_class_path": "somewhere.Else"}
    assert hparam_mismatches(other, _hp()) == [
        "model class: checkpoint somewhere.Else, command line topogpt.lightning.pretrain.PretrainModule"
    ]


def test_a_legacy_checkpoint_matches_the_model_built_from_it():
    """The pre-BEV-grid fixture compares under today's names (`topogpt.checkpoints`)."""
    from topogpt.checkpoints import upgrade_hparams
    from topogpt.lightning.pretrain import PretrainModule

    ckpt = load_checkpoint(LEGACY)
    hp = upgrade_hparams(ckpt["hyper_parameters"])
    model = PretrainModule(**{k: v for k, v in hp.items() if not k.startswith("_")})
    assert hparam_mismatches(ckpt["hyper_parameters"], model.hparams) == []
    assert shape_mismatches(ckpt["state_dict"], model) == []
    check_model_matches(ckpt, model, "fixture")


def test_shape_mismatches_are_refused_with_the_parameter_named():
    model = torch.nn.Linear(3, 4)
    ckpt = {"state_dict": {"weight": torch.zeros(4, 5), "bias": torch.zeros(4), "extra": torch.zeros(1)}}
    assert shape_mismatches(ckpt["state_dict"], model) == ["weight: checkpoint (4, 5), model (4, 3)"]
    with pytest.raises(CheckpointError, match=r"here: the checkpoint's weights do not fit .*\n  weight: checkpoint"):
        check_model_matches(ckpt, model, "here")


def test_a_checkpoint_of_a_python_fit_with_a_datamodule_object_loads(tmp_path, carla_small):
    """`Trainer.fit(model, datamodule=CarlaDataModule(...))` keeps the DataModule's settings objects among its
    hyper-parameters (the CLI keeps plain data): they are allowed types, rebuilt without running code."""
    import lightning as L

    from topogpt.data.batches.datamodule import CarlaDataModule
    from topogpt.data.cameras.sensors import SensorConfig
    from topogpt.data.scene.bev import BEVGrid
    from topogpt.lightning import PretrainModule

    bev = BEVGrid((-52.0, 52.0), (-32.0, 32.0), raster_size=(32, 64), n_bins_x=32, n_bins_y=32)  # carla_small's box
    sensors = SensorConfig(rig="openlanev2_B", scale=1 / 32)
    dm = CarlaDataModule(data_dir=str(carla_small), bev=bev, batch_size=2, num_workers=0, sensors=sensors)
    model = PretrainModule(preset="topogpt-debug", bev=bev, tokenizer=dm.hparams.tokenizer, eval_every_n_epochs=0)
    trainer = L.Trainer(
        accelerator="cpu", max_steps=1, limit_val_batches=0, logger=False, enable_checkpointing=False,
        enable_progress_bar=False, enable_model_summary=False, default_root_dir=str(tmp_path),
    )  # fmt: skip
    trainer.fit(model, datamodule=dm)
    trainer.save_checkpoint(tmp_path / "python_fit.ckpt")
    hp = load_checkpoint(tmp_path / "python_fit.ckpt")["datamodule_hyper_parameters"]
    assert hp["sensors"] == sensors and hp["bev"] == bev and hp["augment"] == dm.hparams.augment
    marker = tmp_path / "marker"  # and a pickle that would run code is refused as before
    torch.save({"datamodule_hyper_parameters": {"sensors": MakesMarker(marker)}}, tmp_path / "evil.ckpt")
    with pytest.raises(CheckpointError, match="refused to load"):
        load_checkpoint(tmp_path / "evil.ckpt")
    assert not marker.exists()
