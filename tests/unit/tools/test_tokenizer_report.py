"""tokenizer_report: errors shrink with finer bins, every edge of the built-in graphs comes back, CLI + JSON."""

import json

import pytest

from topogpt.data.scene.examples import example_graphs
from topogpt.tools.tokenizer_report import format_report, main, tokenizer_report


def test_report_over_bins():
    graphs = example_graphs()[:6]
    rep = tokenizer_report(graphs, bins=(32, 128))
    lo, hi = rep[32], rep[128]
    for r, bins in ((lo, 32), (hi, 128)):
        half_bin = 0.5 * max(104.0, 64.0) / bins
        assert r["endpoint_err_max_m"] <= half_bin * 2**0.5 + 1e-6  # half a bin per axis
        assert r["edges_recovered_share"] == 1.0
        assert r["scenes"] == len(graphs)
    assert hi["endpoint_err_mean_m"] < lo["endpoint_err_mean_m"] / 2
    assert hi["frechet_mean_m"] < lo["frechet_mean_m"]
    assert lo["seq_len_max"] >= lo["seq_len_mean"] > 0
    table = format_report(rep)
    assert table.count("\n| ") == 2 and "6 scenes" in table


def test_report_decodes_through_the_tokenizers_point_meaning():
    """The decoded lanes are the tokenizer's own (`tokens_to_control`): the token order changes no number, and the
    on-curve points keep the paper's Frechet error (read as control points they would not)."""
    graphs = example_graphs()[:6]
    paper = tokenizer_report(graphs, bins=(64,))[64]
    assert tokenizer_report(graphs, bins=(64,), point_order="ends_first")[64] == paper
    on_curve = tokenizer_report(graphs, bins=(64,), point_param="on_curve")[64]
    assert on_curve["frechet_mean_m"] < 2 * paper["frechet_mean_m"] + 0.1


def test_cli_writes_json(tmp_path, capsys):
    out = tmp_path / "rep.json"
    rep = main(["--bins", "64", "--json", str(out)])
    assert json.loads(out.read_text())["64"]["edges_recovered_share"] == pytest.approx(rep[64]["edges_recovered_share"])
    assert "built-in example graphs" in capsys.readouterr().out


def test_cli_takes_the_range_the_shards_were_cut_at(carla_small, capsys):
    common = ["--shards", str(carla_small / "validation"), "--limit", "4", "--bins", "64"]
    full = main(common)
    assert "BEV x [-52.0, 52.0] m, y [-32.0, 32.0] m" in capsys.readouterr().out  # from its stats.json
    half = main([*common, "--x_range", "-26", "26", "--y_range", "-16", "16"])
    assert "BEV x [-26.0, 26.0] m, y [-16.0, 16.0] m" in capsys.readouterr().out
    assert half[64]["clipped_share"] > full[64]["clipped_share"]  # lanes run past the smaller box
