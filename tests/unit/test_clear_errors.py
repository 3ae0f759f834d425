"""Inputs that used to fail deep inside, or quietly: each now gets a message that names the file and the field, and
says what to do (issue 28)."""

import pickle
from pathlib import Path

import lightning as L
import numpy as np
import pytest

from tests.unit.lightning.test_finetune import BEV, SMALL, TOKENIZER
from topogpt import evaluate as ev
from topogpt.checkpoints import CheckpointError
from topogpt.cli import cli_main, local_ckpt_path
from topogpt.data.openlanev2.export import ExportConfig, export
from topogpt.data.openlanev2.format import submission, write_submission
from topogpt.data.scene.lane_graph import LaneGraph
from topogpt.lightning import PretrainModule
from topogpt.lightning.finetune import FinetuneModule

ROOT = Path(__file__).resolve().parents[2]
FINETUNE = ["--config", "configs/finetune/base.yaml", "--config", "configs/debug/finetune_tiny.yaml"]


def lightning_checkpoint(module: L.LightningModule, path) -> str:
    """`module` saved the way a fit saves it (Trainer.save_checkpoint, its hooks included)."""
    trainer = L.Trainer(accelerator="cpu", logger=False, enable_checkpointing=False, enable_progress_bar=False)
    trainer.strategy.connect(module)
    trainer.save_checkpoint(path)
    return str(path)


@pytest.fixture(scope="module")
def finetuned(tmp_path_factory):
    d = tmp_path_factory.mktemp("ckpts")
    pre = lightning_checkpoint(PretrainModule(preset="topogpt-debug", bev=BEV, tokenizer=TOKENIZER), d / "pre.ckpt")
    module = FinetuneModule(pretrained=pre, bev=BEV, tokenizer=TOKENIZER, **SMALL)
    return lightning_checkpoint(module, d / "fine.ckpt")


def test_pretrained_at_a_finetuning_checkpoint_says_so_first(finetuned, monkeypatch, capsys):
    monkeypatch.chdir(ROOT)
    with pytest.raises(CheckpointError, match="a FinetuneModule checkpoint, not a PretrainModule one") as e:
        cli_main([*FINETUNE, "--model.init_args.pretrained", finetuned], run=False)
    err = capsys.readouterr().err
    assert err.startswith(f"error: --model.init_args.pretrained {finetuned}: a FinetuneModule checkpoint"), err
    assert "lora_A" not in str(e.value) and "Namespace(" not in str(e.value)


def test_a_bad_rig_is_the_message_not_a_namespace_dump(monkeypatch, capsys):
    monkeypatch.chdir(ROOT)
    args = ["--config", "configs/finetune/base.yaml", "--config", "configs/finetune/carla_tiny.yaml"]
    args += ["--data", "configs/data/carla_half_cameras.yaml", "--data.init_args.sensors.rig", "nope"]
    with pytest.raises(ValueError, match=r"^SensorConfig: unknown rig 'nope'") as e:
        cli_main(args, run=False)
    assert "Namespace(" not in str(e.value) and "Does not validate" not in str(e.value)
    assert capsys.readouterr().err.startswith("error: SensorConfig: unknown rig 'nope'")


def test_weights_null_on_the_command_line_is_none(monkeypatch):
    monkeypatch.chdir(ROOT)
    cli = cli_main([*FINETUNE, "--model.init_args.scheme", "scratch", "--model.init_args.bev_encoder.weights", "null"],
                   run=False)  # fmt: skip
    assert cli.model.settings["bev_encoder"].weights is None
    assert cli.model.hparams.bev_encoder["weights"] is None


def test_ckpt_path_at_a_directory_names_its_checkpoints(tmp_path, finetuned):
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / "last.ckpt").write_bytes(open(finetuned, "rb").read())
    with pytest.raises(CheckpointError, match=r"a directory, not a checkpoint file; .*checkpoints/last\.ckpt"):
        local_ckpt_path(str(run))
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(CheckpointError, match="holds no .ckpt file"):
        local_ckpt_path(str(empty))
    sharded = tmp_path / "sharded"
    sharded.mkdir()
    (sharded / ".metadata").write_bytes(b"")
    assert local_ckpt_path(str(sharded)) is None  # torch.distributed.checkpoint: Lightning reads it


def test_export_before_prepare_says_how_to_prepare(tmp_path):
    cfg = ExportConfig(data_dir=str(tmp_path / "carla_half"), output_dir=str(tmp_path / "out"))
    with pytest.raises(FileNotFoundError, match=r"no prepared split at .*carla_half/train.*Prepare the dataset first"):
        export(cfg)
    assert not (tmp_path / "out").exists()


def test_confidences_outside_0_1_are_refused(tmp_path, capsys):
    lanes = np.stack([np.linspace([0, 0], [10, 0], 11), np.linspace([0, 4], [10, 4], 11)]).astype(np.float32)
    graph = LaneGraph(lanes, name="val/seg/0", z=np.zeros((2, 11), np.float32))
    gt = {("val", "seg", "0"): {"annotation": submission([graph])["results"][("val", "seg", "0")]["predictions"]}}
    gt[("val", "seg", "0")]["annotation"]["topology_lclc"] = np.zeros((2, 2))
    with (tmp_path / "gt.pkl").open("wb") as f:
        pickle.dump(gt, f)
    for bad in (-0.5, 1.5, float("nan")):
        sub = submission([graph.replace(scores=np.array([0.9, 0.5], np.float32))])
        sub["results"][("val", "seg", "0")]["predictions"]["lane_centerline"][1]["confidence"] = bad
        write_submission(tmp_path / "sub.pkl", sub)
        assert ev.main(["--gt", str(tmp_path / "gt.pkl"), "--pred", str(tmp_path / "sub.pkl"), "--no-progress"]) == 2
        err = capsys.readouterr().err
        assert "lane_centerline[1].confidence" in err and "not a confidence in [0, 1]" in err, err
    write_submission(tmp_path / "sub.pkl", submission([graph.replace(scores=np.array([0.9, 1.0], np.float32))]))
    assert ev.main(["--gt", str(tmp_path / "gt.pkl"), "--pred", str(tmp_path / "sub.pkl"), "--no-progress"]) == 0
