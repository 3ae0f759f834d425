"""Every point of every sweep file rehearsed: the sweep's run files, configs/rehearse/<stage>.yaml, then the point's
arguments (as `wandb agent` passes them), two training steps and a validation each."""

from __future__ import annotations

import math

import pytest

from tests.rehearsal.runs import rehearse, sweep_points

POINTS = sweep_points()


@pytest.mark.slow
@pytest.mark.parametrize("name", list(POINTS))
def test_sweep_point_trains_and_validates(name, workspace):
    run = POINTS[name]
    with workspace(run.subset):
        cli = rehearse(run)
    assert cli.trainer.state.finished and cli.trainer.global_step == 2, name
    assert math.isfinite(float(cli.trainer.callback_metrics["val/loss"]))
    for arg in run.args:  # the point's setting reached the model or the data
        key, _, value = arg.removeprefix("--").partition("=")
        if key.startswith("model.init_args.") and key.count(".") == 2 and key != "model.init_args.pretrained":
            assert str(cli.model.hparams[key.rsplit(".", 1)[1]]) == value, arg
