"""End to end through the CLI on real (small) CARLA shards: fit, checkpoint, resume, predict."""

import csv
from pathlib import Path

import pytest
import torch

from topogpt.cli import cli_main

ROOT = Path(__file__).resolve().parents[2]
BASE = str(ROOT / "configs/pretrain/base.yaml")
TINY = str(ROOT / "configs/debug/tiny.yaml")


def _args(data_dir, out, steps, extra=()):
    return [
        "fit",
        "--config",
        BASE,
        "--config",
        TINY,
        f"--data.init_args.data_dir={data_dir}",
        "--data.init_args.prepare_config=null",
        "--trainer.fast_dev_run=false",
        f"--trainer.max_steps={steps}",
        "--trainer.limit_val_batches=1",
        "--trainer.val_check_interval=2",
        "--trainer.check_val_every_n_epoch=null",
        "--trainer.log_every_n_steps=1",
        f"--trainer.default_root_dir={out}",
        "--trainer.logger=lightning.pytorch.loggers.CSVLogger",
        f"--trainer.logger.save_dir={out}",
        "--trainer.logger.name=csv",
        "--trainer.logger.version=0",
        "--trainer.callbacks+=lightning.pytorch.callbacks.ModelCheckpoint",
        f"--trainer.callbacks.dirpath={out}/ckpt",
        "--trainer.callbacks.save_last=true",
        "--trainer.callbacks.every_n_train_steps=2",
        "--seed_everything=0",
        *extra,
    ]


def _losses(out):
    with open(Path(out) / "csv" / "version_0" / "metrics.csv") as f:
        return {int(r["step"]): float(r["train/loss"]) for r in csv.DictReader(f) if r.get("train/loss")}


def test_debug_config_fast_dev_run(carla_small, tmp_path):
    cli = cli_main(
        [
            "fit",
            "--config",
            BASE,
            "--config",
            TINY,
            f"--data.init_args.data_dir={carla_small}",
            f"--trainer.default_root_dir={tmp_path}",
        ]
    )
    assert cli.trainer.global_step == 2


@pytest.mark.slow
def test_resume_continues_step_count_and_loss(carla_small, tmp_path):
    """One training split: the resumed run sees the same batches, so its loss curve is the straight one."""
    one = ["--data.init_args.train_split=train"]
    straight = tmp_path / "straight"
    cli_main(_args(carla_small, straight, 6, one))
    full = _losses(straight)
    first = tmp_path / "resumed"
    cli_main(_args(carla_small, first, 4, one))
    before = _losses(first)
    ckpt = first / "ckpt" / "last.ckpt"
    assert torch.load(ckpt, map_location="cpu", weights_only=False)["global_step"] == 4
    cli = cli_main(_args(carla_small, first, 6, [*one, f"--ckpt_path={ckpt}"]))
    assert cli.trainer.global_step == 6
    resumed = {**before, **_losses(first)}  # the CSV of the resumed run holds steps 4-5
    assert sorted(full) == sorted(resumed) == [0, 1, 2, 3, 4, 5]
    # The same batches in the same order with the same weights: the resumed curve is the straight one.
    for step in range(6):
        assert resumed[step] == pytest.approx(full[step], rel=1e-4, abs=1e-4), step


@pytest.mark.slow
def test_resume_of_a_mixture_continues(carla_small, tmp_path):
    """The default CARLA mixture (train + highway splits): same step count, the loss goes on where it was.

    Not bit-exact: litdata 0.2.76 restores a CombinedStreamingDataset from per-member sample counts that, at
    checkpoint time, run ahead of the batches Lightning has consumed (Lightning also prefetches one batch from
    a loader without a length, which a weighted mixture is). The resumed run's first batch is not the
    straight run's; the weights, optimizer state and step count are restored exactly.
    """
    first = tmp_path / "resumed"
    cli_main(_args(carla_small, first, 4))
    before = _losses(first)
    ckpt = first / "ckpt" / "last.ckpt"
    cli = cli_main(_args(carla_small, first, 6, [f"--ckpt_path={ckpt}"]))
    assert cli.trainer.global_step == 6
    resumed = {**before, **_losses(first)}
    assert sorted(resumed) == [0, 1, 2, 3, 4, 5]
    spread = max(before.values()) - min(before.values())
    assert abs(resumed[4] - before[3]) <= 2 * spread + 1e-3  # continuous: no jump back to the initial loss


def test_predict_writes_graphs(carla_small, tmp_path):
    cli = cli_main(_args(carla_small, tmp_path, 2))
    ckpt = tmp_path / "ckpt" / "last.ckpt"
    pred = cli_main(
        [
            "predict",
            "--config",
            BASE,
            "--config",
            TINY,
            f"--data.init_args.data_dir={carla_small}",
            "--data.init_args.prepare_config=null",
            f"--ckpt_path={ckpt}",
            "--trainer.fast_dev_run=false",
            "--trainer.limit_predict_batches=1",
            f"--trainer.default_root_dir={tmp_path}",
        ]
    )
    del cli
    out = pred.trainer.predict_loop.predictions
    assert len(out) == 1 and all(hasattr(g, "lanes") for g in out[0])


@pytest.mark.slow
def test_kill_9_then_resume_across_an_epoch_boundary_replays_the_run(carla_small, tmp_path):
    """`python cli.py fit` killed with SIGKILL mid-epoch, resumed from `--ckpt_path last`, gives every loss of the
    uninterrupted run and its epoch count, through the next epoch boundaries (one training split: exact)."""
    import os
    import signal
    import subprocess
    import sys

    one = ["--data.init_args.train_split=train", "--trainer.callbacks.every_n_train_steps=1"]
    straight = tmp_path / "straight"
    cli = cli_main(_args(carla_small, straight, 1, one))
    per_epoch = len(cli.trainer.train_dataloader)  # batches of one epoch
    steps = 2 * per_epoch + 3
    cli = cli_main(_args(carla_small, straight, steps, one))
    full, epochs = _losses(straight), cli.trainer.current_epoch
    kill_at = per_epoch - 2  # mid-epoch 0: the resumed run crosses two epoch boundaries
    killed = tmp_path / "killed"
    args = [*_args(carla_small, killed, steps, one), "--trainer.callbacks+=tests.integration.callbacks.KillAt",
            f"--trainer.callbacks.step={kill_at}"]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run([sys.executable, str(ROOT / "cli.py"), *args], cwd=ROOT, env=env, capture_output=True)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()[-2000:]
    saved = torch.load(killed / "ckpt" / "last.ckpt", map_location="cpu", weights_only=True)
    assert saved["global_step"] == kill_at - 1
    cli = cli_main(_args(carla_small, killed, steps, [*one, f"--ckpt_path={killed}/ckpt/last.ckpt"]))
    resumed = _losses(killed)  # the resumed run's CSV: steps kill_at - 1 ... steps - 1
    assert sorted(resumed) == list(range(kill_at - 1, steps))
    for step, loss in resumed.items():
        assert loss == pytest.approx(full[step], rel=1e-6, abs=1e-6), step
    assert cli.trainer.global_step == steps and cli.trainer.current_epoch == epochs
