"""Every point of every sweep file rehearsed: the sweep's run files, configs/rehearse/<stage>.yaml, then the point's
arguments (as `wandb agent` passes them), two training steps and a validation each. The OpenLane-V2 sweeps' points
(Tables 3-5) run under two-rank DDP, as their configs/trainer/gpu.yaml asks: tests/rehearsal/test_ddp.py."""

from __future__ import annotations

import math

import pytest

from tests.rehearsal.runs import OPENLANEV2_POINTS, point_settings, rehearse, sweep_points

POINTS = {name: run for name, run in sweep_points().items() if name not in OPENLANEV2_POINTS}


@pytest.mark.slow
@pytest.mark.parametrize("name", list(POINTS))
def test_sweep_point_trains_and_validates(name, workspace):
    run = POINTS[name]
    with workspace(run.subset):
        cli = rehearse(run)
    assert cli.trainer.state.finished and cli.trainer.global_step == 2, name
    assert math.isfinite(float(cli.trainer.callback_metrics["val/loss"]))
    for key, value in point_settings(run).items():  # the point's setting reached the model
        assert str(cli.model.hparams[key]) == value, (name, key)
