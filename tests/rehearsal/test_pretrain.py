"""Every pre-training run file rehearsed as shipped (plus configs/rehearse/pretrain.yaml): S / M / L on the paper's
source mixture and S on CARLA (configs/data/carla.yaml), the CPU main job and its x4 experiment, the debug run.

The recipes also run on their own schedule: S / M / L train the paper's epochs (no `max_steps`: one epoch over the
length-free litdata mixture, validation every quarter epoch) and the main job its step-counted schedule (6 steps,
validation every 3); each validates, checkpoints and resumes, and the logged LR follows the warm-up + cosine formula
to the end of the run.
"""

import csv
import math
from pathlib import Path

import pytest
import torch

from tests.rehearsal.runs import RUNS, rehearse

PRETRAIN = [name for name in RUNS if name.startswith("pretrain:")]


@pytest.mark.slow
@pytest.mark.parametrize("name", PRETRAIN)
def test_pretraining_run_fits_and_validates(name, workspace):
    with workspace() as ws:
        cli = rehearse(name)
        trainer = cli.trainer
        assert trainer.state.finished and trainer.global_step == 2
        assert math.isfinite(float(trainer.callback_metrics["val/loss"]))
        if name != "pretrain:debug":  # fast_dev_run writes no checkpoint
            assert ws.newest_checkpoint().is_file()


#: the recipe's own schedule back over the fragment's two steps (the warm-up shortened so the cosine shows)
RECIPE = {
    "pretrain:S": ["--trainer.max_steps=-1", "--trainer.limit_train_batches=1.0", "--trainer.val_check_interval=0.25"],
    "pretrain:main_job": [
        "--trainer.limit_train_batches=1.0", "--trainer.val_check_interval=3", "--trainer.check_val_every_n_epoch=null",
    ],
}  # fmt: skip
RECIPE["pretrain:M"] = RECIPE["pretrain:L"] = RECIPE["pretrain:S"]
CSV = ["--trainer.logger=lightning.pytorch.loggers.CSVLogger", "--trainer.logger.save_dir=runs",
       "--trainer.logger.name=csv", "--trainer.logger.version=0"]  # fmt: skip


def _rows(key):
    with open(Path("runs") / "csv" / "version_0" / "metrics.csv") as f:
        return {int(r["step"]): float(r[key]) for r in csv.DictReader(f) if r.get(key)}


@pytest.mark.slow
@pytest.mark.parametrize("name", list(RECIPE))
def test_recipe_validates_checkpoints_and_resumes_on_its_schedule(name, workspace):
    carla = name == "pretrain:main_job"
    base = [*RECIPE[name], *CSV, "--model.init_args.scheduler.init_args.warmup_steps=3"]
    stop = [*base, "--trainer.max_steps=6" if carla else "--trainer.max_epochs=1"]
    with workspace():
        cli = rehearse(name, extra=tuple(stop))
        trainer, module = cli.trainer, cli.model
        steps = trainer.global_step
        assert steps > 0 and trainer.state.finished
        val = _rows("val/loss")
        assert val and all(math.isfinite(v) for v in val.values())
        if not carla:
            per_epoch = trainer.num_training_batches
            assert steps == per_epoch == len(trainer.train_dataloader) > 0
            assert len(val) == 4  # every quarter of the epoch
        # the LR of every step: linear warm-up over 3 steps, then the cosine to 10 % at the run's end
        lr = _rows("lr-AdamW/pg1")
        lr0 = module.optimizers().param_groups[0]["initial_lr"]
        end = steps if not carla else 6
        for s, v in lr.items():
            f = (s + 1) / 3 if s < 3 else 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(1.0, (s - 3) / (end - 3))))
            assert v == pytest.approx(lr0 * f, rel=1e-5), (s, v)
        assert sorted(lr) == list(range(steps))
        # the checkpoint resumes: a longer run continues from its step and epoch count
        ckpt = next((Path("runs") / "csv" / "version_0" / "checkpoints").glob("last*.ckpt"))
        saved = torch.load(ckpt, map_location="cpu", weights_only=True)["global_step"]  # the last validation's step
        assert 0 < saved <= steps
        resume = [*base, "--trainer.max_steps=8" if carla else "--trainer.max_epochs=2"]
        cli = rehearse(name, extra=(*resume, f"--ckpt_path={ckpt}"))
        assert cli.trainer.global_step == (8 if carla else 2 * steps)
        if not carla:
            assert cli.trainer.current_epoch == 2
        assert _rows("train/loss").keys() >= set(range(saved, cli.trainer.global_step))
