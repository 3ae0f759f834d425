"""`scripts/whole_path.sh` end to end at tiny sizes (`REHEARSE=1`: the rehearsal fragments, 4 exported frames), in a
workspace holding only the prepared CARLA towns: it pre-trains, fine-tunes, exports the held-out town, predicts it
from the fine-tuned checkpoint alone and scores the submission."""

from __future__ import annotations

import json
import math
import os
import subprocess

import pytest

from tests.rehearsal.runs import ROOT, Workspace


@pytest.mark.slow
def test_whole_path_script_runs_end_to_end(carla_half, tmp_path):
    ws = Workspace(tmp_path / "ws", {"data/carla_half": carla_half})
    env = {**os.environ, "REHEARSE": "1", "TOPOGPT_WORK": str(ws.root), "WANDB_MODE": "offline"}
    env.pop("PRETRAINED", None)
    proc = subprocess.run(["bash", str(ROOT / "scripts/whole_path.sh")], cwd=tmp_path, env=env, capture_output=True,
                          timeout=900)  # fmt: skip
    assert proc.returncode == 0, proc.stderr.decode()[-4000:]
    scores = json.loads((ws.root / "runs" / "submission_carla_A.json").read_text())
    assert all(math.isfinite(scores[k]) for k in ("M-P", "M-R", "M-T", "G-IoU", "APLS"))
    frames = json.loads((ws.root / "data/openlanev2_carla_A/data_dict_subset_A.json").read_text())
    assert sum(len(seg) for seg in frames["val"].values()) == 4  # the script exported the held-out town itself
    assert (ws.root / "runs" / "pretrain_main.ckpt").resolve().is_file()
