"""Training-curve plot from a Lightning CSV log: parsing sparse rows, the PNG, the summary, bad input."""

import cv2
import numpy as np
import pytest

from topogpt.tools.curves import main, plot_curves, read_curves, summarize

LOG = """epoch,lr-AdamW,step,train/loss,val/loss,val/token_acc
,0.001,9,,,
0,,9,7.5,,
0,,19,6.5,,
0,,19,,6.9,0.2
0,,29,nan,,
0,,39,5.0,,
0,,39,,5.5,0.4
"""


@pytest.fixture
def log(tmp_path):
    p = tmp_path / "csv" / "version_0" / "metrics.csv"
    p.parent.mkdir(parents=True)
    p.write_text(LOG)
    return p


def test_read_skips_empty_and_non_finite_cells(log):
    c = read_curves(log, ["train/loss", "val/token_acc", "val/M-R"])
    assert set(c) == {"train/loss", "val/token_acc"}  # absent metrics are left out
    np.testing.assert_array_equal(c["train/loss"], [[9, 7.5], [19, 6.5], [39, 5.0]])
    np.testing.assert_array_equal(c["val/token_acc"], [[19, 0.2], [39, 0.4]])
    assert set(read_curves(log)) == {"lr-AdamW", "train/loss", "val/loss", "val/token_acc"}


def test_plot_writes_one_panel_per_metric(log, tmp_path):
    c = read_curves(log, ["train/loss", "val/loss", "val/token_acc", "lr-AdamW"])
    out = plot_curves(c, tmp_path / "c.png", panel=(200, 300), cols=3)
    img = cv2.imread(str(out))
    assert img.shape == (400, 900, 3)  # 4 panels -> 2 rows of 3
    drawn = (img[:200, :300] != 255).any(-1).mean()
    blank = (img[200:, 600:] != 255).any(-1).mean()
    assert drawn > 0.02 and blank == 0.0


def test_summary_and_cli(log, capsys):
    assert "min 5 @ 39" in summarize(read_curves(log, ["train/loss"]))
    out = main([str(log), "--keys", "train/loss", "val/loss"])
    assert out == log.with_name("curves.png") and out.is_file()
    assert "val/loss" in capsys.readouterr().out


def test_bad_input_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="no metrics log"):
        read_curves(tmp_path / "missing.csv")
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n1,2\n")
    with pytest.raises(ValueError, match="no 'step' column"):
        read_curves(bad)
    with pytest.raises(ValueError, match="nothing to plot"):
        plot_curves({}, tmp_path / "x.png")
