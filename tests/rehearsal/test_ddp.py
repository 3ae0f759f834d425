"""configs/trainer/gpu.yaml as shipped but for the accelerator and the device count (`cpu`, 2 ranks, its own `ddp`
strategy, which refuses parameters left without a gradient): every row of the paper's Tables 4-6 on OpenLane-V2 (the
points of configs/sweeps/openlanev2_{A,B}_{schemes,losses,steps}.yaml) takes two optimizer steps on both ranks."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from tests.rehearsal.runs import ROOT, sweep_points

ROWS = [name for name in sweep_points() if name.startswith("sweep:openlanev2_")]


@pytest.mark.ddp
@pytest.mark.slow
@pytest.mark.parametrize("subset", ["A", "B"])
def test_every_table_row_trains_under_two_rank_ddp(subset, workspace):
    rows = [r for r in ROWS if r.startswith(f"sweep:openlanev2_{subset}_")]
    assert len(rows) == 12
    ws = workspace(subset)
    out = ws.root / "ranks"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "WANDB_MODE": "offline"}
    proc = subprocess.run(
        [sys.executable, str(ROOT / "tests/rehearsal/ddp_rows.py"), str(ws.root), str(out), *rows],
        cwd=ws.root, env=env, capture_output=True, timeout=900,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr.decode()[-4000:]
    ranks = [json.loads((out / f"rank{r}.json").read_text()) for r in (0, 1)]
    for rank in ranks:
        assert rank["world_size"] == 2
        assert rank["steps"] == {row: 2 for row in rows}
