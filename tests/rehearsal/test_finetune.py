"""Every fine-tuning run file rehearsed as shipped (plus configs/rehearse/finetune.yaml): fit from the rehearsed
pre-training checkpoint it names, then, with the fine-tuned checkpoint alone (no `pretrained`), validate, predict a
submission and score it with `python -m topogpt.evaluate`. The paper's OpenLane-V2 runs read our export of the CARLA
towns, each subset with its own rig, on the official and the geographic split; `_carla_export` is the OpenLane-V2 run
on the export at the main job's box (predict_carla_*.yaml supplies box and tokenizer), from the main job's prior."""

from __future__ import annotations

import json
import math

import pytest

from tests.rehearsal.runs import GEOGRAPHIC, PREDICT, RUNS, rehearse
from topogpt import evaluate

FINETUNE = [name for name in RUNS if name.startswith("finetune:")]


@pytest.mark.slow
@pytest.mark.parametrize("name", FINETUNE)
def test_finetuning_run_fits_validates_predicts_and_scores(name, workspace):
    run = RUNS[name]
    with workspace(run.subset) as ws:
        fit = rehearse(run)
        assert fit.trainer.state.finished and fit.trainer.global_step == 2
        assert math.isfinite(float(fit.trainer.callback_metrics["val/loss"]))
        if GEOGRAPHIC[0] in run.args:
            assert fit.datamodule.hparams.split_mode == "geographic" and len(fit.datamodule.val_set) > 0
        if name not in PREDICT:
            return
        ckpt = ws.newest_checkpoint()
        alone = run.standalone()
        val = rehearse(alone, "validate", (f"--ckpt_path={ckpt}",))
        assert math.isfinite(float(val.trainer.callback_metrics["val/loss"]))
        config, submission, gt, frames = PREDICT[name]
        rehearse(alone.standalone(*(config,) if config else ()), "predict", (f"--ckpt_path={ckpt}",))
        assert evaluate.main(["--gt", gt, "--pred", submission, "--json", "runs/scores.json", "--no-progress",
                              *frames]) == 0  # fmt: skip
        scores = json.loads((ws.root / "runs" / "scores.json").read_text())
        for key in ("M-P", "M-R", "M-T", "G-IoU", "TOP_ll", "DET_l"):
            assert key in scores and math.isfinite(scores[key]), (key, scores.get(key))
