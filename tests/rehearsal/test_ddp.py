"""configs/trainer/gpu.yaml as shipped but for the accelerator and the device count (`cpu`, 2 ranks, its own `ddp`
strategy, which refuses parameters left without a gradient): every row of the paper's Tables 3-5 on OpenLane-V2 (every
point of configs/sweeps/openlanev2_{A,B}_{schemes,losses,steps}.yaml, rehearsed as the sweep runs it) takes two
optimizer steps on both ranks, validates, and has its point's setting."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import pytest

from tests.rehearsal.runs import OPENLANEV2_POINTS, ROOT, point_settings, sweep_points


@pytest.mark.ddp
@pytest.mark.slow
def test_every_table_row_trains_under_two_rank_ddp(workspace, tmp_path):
    rows = OPENLANEV2_POINTS
    files = {row.split(":")[1] for row in rows}
    assert files == {f"openlanev2_{s}_{t}" for s in "AB" for t in ("schemes", "losses", "steps")}  # configs/sweeps/
    assert len(rows) == 24  # 2 subsets x 3 tables (4, 5, 6) x 4 rows
    for subset in ("A", "B"):  # the workspaces the script changes into: tmp_path/ws_A, tmp_path/ws_B
        workspace(subset)
    out = tmp_path / "ranks"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "WANDB_MODE": "offline"}
    proc = subprocess.run(
        [sys.executable, str(ROOT / "tests/rehearsal/ddp_rows.py"), str(tmp_path), str(out), *rows],
        cwd=tmp_path, env=env, capture_output=True, timeout=900,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr.decode()[-4000:]
    ranks = [json.loads((out / f"rank{r}.json").read_text()) for r in (0, 1)]
    points = sweep_points()
    for rank in ranks:
        assert rank["world_size"] == 2 and sorted(rank["rows"]) == sorted(rows)
        for row, rec in rank["rows"].items():
            assert rec["steps"] == 2 and math.isfinite(rec["val_loss"]), (row, rec)
            for key, value in point_settings(points[row]).items():
                assert rec["hparams"][key] == value, (row, key)
    assert ranks[0]["rows"] == ranks[1]["rows"]  # the ranks agree (synced validation)
