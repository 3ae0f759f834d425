"""Every notebook under notebooks/ runs top to bottom (its code cells, in order, in one namespace)."""

import json
import os
from pathlib import Path

import pytest

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))


def test_there_are_notebooks():
    assert NOTEBOOKS


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs(path, tmp_path, monkeypatch):
    nb = json.loads(path.read_text())
    assert nb["nbformat"] == 4
    monkeypatch.chdir(tmp_path)  # relative paths (runs/, data/) land in the temporary folder
    env: dict = {"__name__": "__main__"}
    for i, cell in enumerate(c for c in nb["cells"] if c["cell_type"] == "code"):
        src = "".join(cell["source"])
        try:
            exec(compile(src, f"{path.name}[code cell {i}]", "exec"), env)
        except Exception as e:
            raise AssertionError(f"{path.name}: code cell {i} failed: {type(e).__name__}: {e}") from e
    assert os.path.isdir(tmp_path / "runs")
