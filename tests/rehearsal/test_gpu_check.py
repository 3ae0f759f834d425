"""benchmarks/gpu_check.py runs its code at tiny sizes on the CPU (`--tiny`), so the GPU check cannot rot before a GPU
runs it: every row of its table is there, each with a figure (figures only, never compared with anything)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys

import pytest

from tests.rehearsal.runs import ROOT


@pytest.mark.slow
def test_gpu_check_prints_its_table_at_tiny_size(tmp_path):
    out = tmp_path / "gpu_check.json"
    env = {**os.environ, "WANDB_MODE": "offline"}
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks/gpu_check.py"), "--tiny", "--json", str(out)],
                          cwd=tmp_path, env=env, capture_output=True, timeout=600)  # fmt: skip
    assert proc.returncode == 0, proc.stderr.decode()[-3000:]
    table = json.loads(out.read_text())
    checks = [(check, setting) for check, setting, _ in table["rows"]]
    assert [c for c, _ in checks] == ["pre-training"] * 3 + ["decoding"] * 2 + ["fine-tuning step"] * 2
    assert [s for _, s in checks][1:3] == ["MFU", "peak memory"]
    assert "120 lanes decoded" in checks[3][1] and "120 lanes decoded" in checks[4][1]
    assert "checkpointing on" in checks[5][1] and "checkpointing off" in checks[6][1]
    for check, setting, figure in table["rows"]:
        assert re.search(r"\d", figure) and "nan" not in figure, (check, setting, figure)
    assert "| check | setting | figure |" in proc.stdout.decode()
