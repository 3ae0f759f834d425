"""Every shipped pre-training run config fits as a user launches it: S / M / L on the paper's source mixture, the CPU
main job, and every sweep's base configs, each with the model shrunk by override and small prepared splits.

Each run trains without `max_steps` where its config has none (the paper's recipe: epochs over a length-free
litdata mixture, validation every quarter epoch), validates, checkpoints and resumes; the logged LR follows the
warm-up + cosine formula to the end of the run's epochs.
"""

import csv
import math
from pathlib import Path

import pytest
import torch
import yaml

from tests.integration.sources import prepare_sources
from topogpt.cli import cli_main

ROOT = Path(__file__).resolve().parents[2]
CFG = ROOT / "configs"
GPU = "configs/trainer/gpu.yaml"  # a GPU trainer; these CPU tests swap in their own trainer settings

#: the model of every run, shrunk (the preset's name and its other settings stay)
SHRINK = {"n_layer": 1, "n_embd": 32, "n_head": 2, "intermediate_size": 64, "encoder_channels": [8, 16, 16]}


def _sweep_bases() -> list[tuple[str, ...]]:
    bases = []
    for f in sorted((CFG / "sweeps").glob("*.yaml")):
        cfgs = tuple(c for c in yaml.safe_load(f.read_text())["configs"] if c != GPU)
        if cfgs[0].startswith("configs/finetune/"):
            continue  # fine-tuning sweeps: tests/integration/test_finetune_cli.py fits the shipped CPU job
        if cfgs not in bases:
            bases.append(cfgs)
    return bases


PAPER = ("configs/pretrain/base.yaml", "configs/pretrain/paper.yaml")
MAIN = ("configs/pretrain/base.yaml", "configs/pretrain/carla_tiny.yaml")
RUNS = {
    "S": (*PAPER, "configs/pretrain/S.yaml"),
    "M": (*PAPER, "configs/pretrain/M.yaml"),
    "L": (*PAPER, "configs/pretrain/L.yaml"),
    "main_job": MAIN,
}
for _base in _sweep_bases():
    if _base not in RUNS.values():
        RUNS["sweep:" + "+".join(Path(c).stem for c in _base[1:])] = _base


@pytest.fixture(scope="module")
def mixture(tmp_path_factory):
    return prepare_sources(tmp_path_factory.mktemp("mixture"))


@pytest.fixture(scope="module")
def carla_half_small(tmp_path_factory):
    """`carla_small`'s towns and splits at the main job's half box (configs/data/carla_half.yaml)."""
    from topogpt.data.prepare import PrepareConfig, prepare
    from topogpt.data.scenes import RetrievalConfig

    out = tmp_path_factory.mktemp("carla_half_small")
    box = yaml.safe_load((CFG / "data" / "carla_half.yaml").read_text())["init_args"]["bev"]
    prepare(
        PrepareConfig(
            source="carla",
            towns=["Town01", "Town02", "Town06"],
            output_dir=str(out),
            splits={"validation": ["carla_Town02"], "highway": ["carla_Town06"]},
            scene=RetrievalConfig(
                pose_spacing=20.0,
                min_pose_distance=15.0,
                x_range=tuple(box["x_range"]),
                y_range=tuple(box["y_range"]),
                max_lanes=60,
            ),
            num_workers=1,
            poses_per_unit=16,
            chunk_size=16,
        )
    )
    return out


def _args(configs, data_args, out, extra=()):
    shrink = [f"--model.init_args.config.{k}={v}" for k, v in SHRINK.items()]
    return [
        "fit",
        *(a for c in configs for a in ("--config", str(ROOT / c))),
        *data_args,
        "--data.init_args.batch_size=4",
        "--data.init_args.num_workers=0",
        *shrink,
        "--model.init_args.scheduler.init_args.warmup_steps=3",
        "--model.init_args.num_eval_samples=2",
        "--model.init_args.eval_batch_size=2",
        "--trainer.accelerator=cpu",
        "--trainer.devices=1",
        "--trainer.strategy=auto",
        "--trainer.precision=32-true",
        "--trainer.limit_val_batches=1",
        "--trainer.log_every_n_steps=1",
        f"--trainer.default_root_dir={out}",
        "--trainer.logger=lightning.pytorch.loggers.CSVLogger",
        f"--trainer.logger.save_dir={out}",
        "--trainer.logger.name=csv",
        "--trainer.logger.version=0",
        "--seed_everything=0",
        *extra,
    ]


def _rows(out, key):
    with open(Path(out) / "csv" / "version_0" / "metrics.csv") as f:
        return {int(r["step"]): float(r[key]) for r in csv.DictReader(f) if r.get(key)}


@pytest.mark.slow
@pytest.mark.parametrize("run", list(RUNS), ids=list(RUNS))
def test_shipped_config_fits_validates_checkpoints_and_resumes(run, mixture, carla_half_small, tmp_path):
    configs = RUNS[run]
    carla = any("carla" in c for c in configs)
    if carla:  # the CPU main job and its sweeps: CARLA; a max_steps config, kept, cut to a few steps
        data = [f"--data.init_args.data_dir={carla_half_small}", "--data.init_args.prepare_config=null"]
        data += ["--data.init_args.val_subset=4"]
        stop = ["--trainer.max_steps=6", "--trainer.val_check_interval=3", "--trainer.max_time=null"]
        resume_stop = ["--trainer.max_steps=8", "--trainer.val_check_interval=3", "--trainer.max_time=null"]
    else:  # the paper's recipe as shipped: epochs (no max_steps) over the source mixture, validation at 0.25
        data = [f"--data.init_args.data_dir={[str(p) for p in mixture.values()]}"]
        stop, resume_stop = ["--trainer.max_epochs=1"], ["--trainer.max_epochs=2"]
    out = tmp_path / "run"
    cli = cli_main(_args(configs, data, out, stop))
    trainer, module = cli.trainer, cli.model
    steps = trainer.global_step
    assert steps > 0 and trainer.state.finished
    val = _rows(out, "val/loss")
    assert val and all(math.isfinite(v) for v in val.values())
    if not carla:
        per_epoch = trainer.num_training_batches
        assert steps == per_epoch == len(trainer.train_dataloader) > 0
        assert len(val) == 4  # every quarter of the epoch
    # the LR of every step: linear warm-up over 3 steps, then the cosine to 10 % at the run's end
    lr = _rows(out, "lr-AdamW/pg1")
    base = module.optimizers().param_groups[0]["initial_lr"]
    end = steps if not carla else 6
    for s, v in lr.items():
        f = (s + 1) / 3 if s < 3 else 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(1.0, (s - 3) / (end - 3))))
        assert v == pytest.approx(base * f, rel=1e-5), (s, v)
    assert sorted(lr) == list(range(steps))
    # the checkpoint resumes: a longer run continues from its step and epoch count
    ckpt = next((out / "csv" / "version_0" / "checkpoints").glob("last*.ckpt"))
    saved = torch.load(ckpt, map_location="cpu", weights_only=True)["global_step"]  # the last validation's step
    assert 0 < saved <= steps
    cli = cli_main(_args(configs, data, out, [*resume_stop, f"--ckpt_path={ckpt}"]))
    assert cli.trainer.global_step == (8 if carla else 2 * steps)
    if not carla:
        assert cli.trainer.current_epoch == 2
    assert _rows(out, "train/loss").keys() >= set(range(saved, cli.trainer.global_step))
