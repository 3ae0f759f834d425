"""The prior probe: raster degradation masks, reconstruction scores, point coverage, sample JSON/PNG, CLI over real
shards, bad checkpoint."""

import json
from pathlib import Path

import cv2
import lightning as L
import numpy as np
import pytest

from tests.unit.tools import random_prior_checkpoint
from topogpt.data.scene.bev import BEVGrid
from topogpt.data.scene.examples import example_graphs
from topogpt.data.scene.lane_graph import LaneGraph
from topogpt.lightning import PretrainModule
from topogpt.metrics import coverage
from topogpt.metrics.functional import lane_level_metrics
from topogpt.tools import prior

pytestmark = pytest.mark.filterwarnings("ignore:.*does not have many workers.*")


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return random_prior_checkpoint(tmp_path_factory.mktemp("prior") / "random.ckpt", max_lanes=12)


def test_degrade_keeps_the_rounded_share():
    graphs = example_graphs()[:8]
    for drop in (0.0, 0.5, 1.0):
        masks = prior.degrade(graphs, drop, seed=3)
        assert [m.sum() for m in masks] == [round((1 - drop) * g.num_lanes) for g in graphs]
    a, b = prior.degrade(graphs, 0.5, seed=3), prior.degrade(graphs, 0.5, seed=3)
    assert all((x == y).all() for x, y in zip(a, b, strict=True))


def test_reconstruction_score_rows(ckpt):
    module = prior.load_prior(str(ckpt))
    graphs = [g for g in example_graphs() if g.num_lanes <= 12][:3]
    rows = prior.reconstruction_scores(module, graphs, [0.0, 0.5])
    assert [r["drop"] for r in rows] == [0.0, 0.5]
    assert rows[0]["drawn_share"] == 1.0 and "undrawn_recall" not in rows[0]
    n = sum(g.num_lanes for g in graphs)
    kept = sum(round(0.5 * g.num_lanes) for g in graphs)
    assert rows[1]["drawn_share"] == pytest.approx(kept / n)
    for r in rows:
        assert 0.0 <= r["M-P"] <= 1.0 and 0.0 <= r["M-R"] <= 1.0
    assert 0.0 <= rows[1]["undrawn_recall"] <= 1.0
    assert 0.0 <= rows[1]["undrawn_points_covered"] <= 1.0 and "undrawn_points_covered" not in rows[0]
    assert prior.format_rows(rows).count("\n") == 3


def test_border_lanes_are_cut_by_the_box_at_both_ends():
    xs = np.linspace(-52, 52, 11)
    through = np.stack([xs, np.full(11, 3.0)], -1)  # cut by the crop at x = -52 and x = 52
    fork = np.stack([np.linspace(-52, 0, 11), np.zeros(11)], -1)  # ends at a fork inside the box
    corner = np.stack([np.linspace(10, 52, 11), np.linspace(32, 20, 11)], -1)  # y = 32 border to x = 52 border
    inside = np.stack([np.linspace(-5, 5, 11), np.zeros(11)], -1)
    g = LaneGraph(lanes=np.stack([through, fork, corner, inside]).astype(np.float32), edges=np.zeros((0, 2), np.int64))
    box = BEVGrid(x_range=(-52, 52), y_range=(-32, 32))
    assert coverage.border_lanes(g, box).tolist() == [True, False, True, False]
    assert coverage.border_lanes(g, BEVGrid(x_range=(-60, 60), y_range=(-32, 32))).tolist() == [False] * 4


def test_reconstruction_scores_border_and_inner_lanes_apart(ckpt, monkeypatch):
    """Predicting exactly the lanes cut at the border finds all of them and none of those ending inside."""
    module = prior.load_prior(str(ckpt))
    x0, x1 = module.bev.x_range
    through = np.stack([np.linspace(x0, x1, 21), np.full(21, 3.0)], -1)
    fork = np.stack([np.linspace(x0, 0, 11), np.full(11, -3.0)], -1)
    gt = LaneGraph(lanes=np.stack([through[::2], fork]).astype(np.float32), edges=np.zeros((0, 2), np.int64))
    pred = gt.subset(np.array([True, False]))
    monkeypatch.setattr(prior, "reconstruct", lambda module, graphs, keeps, null=False: [pred] * len(graphs))
    (row,) = prior.reconstruction_scores(module, [gt], [0.0])
    assert row["border_share"] == 0.5
    assert row["border_recall"] == 1.0 and row["inner_recall"] == 0.0
    assert row["M-R"] == 0.5


def test_reconstruction_scores_a_perfect_reader_of_the_degraded_raster(ckpt, monkeypatch):
    """A fork a -> {b, c} and a lone lane; without c in the raster, a reader sees a and b as one lane: it finds
    only the lone lane (M-R 1/4 against a drawn share of 3/4); from the full raster, what the tokenizer keeps."""
    module = prior.load_prior(str(ckpt))
    x1, y1 = module.bev.x_range[1] / 2, module.bev.y_range[1] / 2
    t = np.linspace(0.0, 1.0, 11)[:, None]
    a = np.hstack([-x1 + x1 * t, 0 * t])
    b = np.hstack([x1 * t, 0 * t])
    c = np.hstack([x1 * t, y1 * t**2])
    lone = np.hstack([-x1 + 2 * x1 * t, -y1 + 0 * t])
    gt = LaneGraph(lanes=np.stack([a, b, c, lone]).astype(np.float32), edges=np.array([[0, 1], [0, 2]]))
    monkeypatch.setattr(prior, "reconstruct", lambda module, graphs, keeps, null=False: [gt] * len(graphs))
    keep = np.array([True, True, False, True])
    monkeypatch.setattr(prior, "degrade", lambda graphs, drop, seed: [keep if drop else np.ones(4, bool)] * len(graphs))
    full, half = prior.reconstruction_scores(module, [gt], [0.0, 0.5])
    tok = module.tokenizer
    ceiling = lane_level_metrics([tok.decode(tok.encode(gt))], [gt], scored=False)  # the tokenizer's round trip
    assert full["reader_recall"] == ceiling["M-R"] > 0.9 and full["reader_precision"] == ceiling["M-P"]
    assert full["reader_topology"] == ceiling["M-T"] > 0.5  # the tokenizer keeps most of the fork's edges
    assert half["drawn_share"] == 0.75
    assert half["reader_recall"] == 0.25 and half["reader_precision"] == 0.5
    assert half["reader_topology"] == 0.0  # a and b read as one lane: no edge of the fork left
    assert half["M-R"] == 1.0 and half["M-T"] == 1.0  # the (patched) model returned the whole GT, edges included
    table = prior.format_rows([full, half])
    assert "perfect reader" in table and "| M-T |" in table
    assert "/ 0.0 |" in table.splitlines()[-1]  # the half raster's reader M-T


def test_reconstruction_scores_the_greedy_set_not_a_confidence_cut_off(ckpt, monkeypatch):
    """Generated lanes carry confidences; at its best-F1 cut-off the scored mode would drop the low-confidence
    fork lane (recall 0.5); the reconstruction as a set finds both lanes."""
    module = prior.load_prior(str(ckpt))
    x0, x1 = module.bev.x_range
    through = np.stack([np.linspace(x0, x1, 11), np.full(11, 3.0)], -1)
    fork = np.stack([np.linspace(x0, 0, 11), np.full(11, -3.0)], -1)
    junk = [np.stack([np.linspace(-5, 5, 11), np.full(11, y)], -1) for y in (15.0, 20.0, -15.0, -20.0)]
    none = np.zeros((0, 2), np.int64)
    gt = LaneGraph(lanes=np.stack([through, fork]).astype(np.float32), edges=none)
    lanes = np.stack([through, fork, *junk]).astype(np.float32)
    pred = LaneGraph(lanes=lanes, edges=none, scores=np.float32([0.9, 0.1, 0.1, 0.1, 0.1, 0.1]))
    assert lane_level_metrics([pred], [gt])["M-R"] == 0.5  # scored mode, for contrast
    monkeypatch.setattr(prior, "reconstruct", lambda module, graphs, keeps, null=False: [pred] * len(graphs))
    (row,) = prior.reconstruction_scores(module, [gt], [0.0])
    assert row["M-R"] == 1.0 and row["M-P"] == pytest.approx(2 / 6)
    assert row["border_recall"] == 1.0 and row["inner_recall"] == 1.0


def test_near_polylines_measures_distance_to_segments_not_vertices():
    lanes = np.array([[[0.0, 0.0], [10.0, 0.0]]])  # one 10 m segment, vertices 10 m apart
    pts = np.array([[5.0, 1.4], [5.0, 1.6], [-1.4, 0.0], [11.0, 1.2], [3.0, -0.5]])
    assert coverage.near_polylines(pts, lanes, 1.5).tolist() == [True, False, True, False, True]
    assert coverage.near_polylines(pts, lanes[:0], 1.5).tolist() == [False] * 5
    assert coverage.near_polylines(pts[:0], lanes, 1.5).shape == (0,)
    assert coverage.near_polylines(pts, lanes, 1.5, chunk=2).tolist() == [True, False, True, False, True]
    assert coverage.near_polylines(pts, lanes[:, :1], 1.5).tolist() == [False, False, True, False, False]  # K = 1


def test_point_coverage_ignores_lane_identity():
    """A GT lane split at a fork and predicted as one unsplit lane scores no lane-level match but full coverage."""
    straight = np.stack([np.linspace(-40, 40, 21), np.zeros(21)], axis=-1)[None].astype(np.float32)
    halves = np.stack([straight[0, :11], straight[0, 10:]])  # (2, 11, 2), split at x = 0
    gt = LaneGraph(lanes=halves, edges=np.array([[0, 1]]))
    pred = LaneGraph(lanes=straight, edges=np.zeros((0, 2), np.int64))
    covered, on_gt = coverage.point_coverage([pred], [gt])
    assert covered == 1.0 and on_gt == 1.0
    far = LaneGraph(lanes=straight + np.float32([0.0, 3.5]), edges=np.zeros((0, 2), np.int64))  # the next lane over
    assert coverage.point_coverage([far], [gt]) == (0.0, 0.0)


def test_cli_over_real_shards(ckpt, carla_small, tmp_path, capsys):
    common = ["--ckpt", str(ckpt), "--data_dir", str(carla_small), "--limit", "2", "--out", str(tmp_path)]
    rows = prior.main(["reconstruct", *common, "--drop", "0.5"])
    assert len(rows) == 1 and json.loads((tmp_path / "reconstruct.json").read_text())[0]["drop"] == 0.5
    gaps = rows[0]["edge_gaps"]
    assert gaps["gt_edges"] >= 0 and rows[0]["reader_edge_gaps"]["gt_edges"] == gaps["gt_edges"]
    assert "Where edges are lost" in capsys.readouterr().out
    h, w = prior.load_prior(str(ckpt)).bev.raster_size
    assert cv2.imread(str(tmp_path / "topology.png")).shape == (4 * h + 4, 4 * (4 * w + 4), 3)  # 2 scenes, GT | prior
    path = prior.main(["sample", *common, "--num_samples", "2", "--num_unconditional", "4", "--top_k", "50"])
    recs = json.loads(path.read_text())
    assert len(recs) == 2
    assert set(recs[0]) == {"scene", "ground_truth", "full", "degraded_50", "none"}
    gt = recs[0]["ground_truth"]
    assert len(recs[0]["degraded_50"]["drawn_lanes"]) == round(0.5 * len(gt["lanes"]))
    assert all(len(recs[0][c]["draws"]) == 2 for c in ("full", "degraded_50", "none"))
    img = cv2.imread(str(tmp_path / "scene_000.png"))
    assert img is not None and img.shape[1] > 3 * img.shape[0] / 2  # three panels side by side, two draws stacked
    scores = json.loads((tmp_path / "plausibility.json").read_text())
    assert scores["num_samples"] == 4 and scores["valid_share"] == 1.0 and scores["settings"]["top_k"] == 50
    assert len(json.loads((tmp_path / "unconditional.json").read_text())) == 4
    assert cv2.imread(str(tmp_path / "plausibility.png")) is not None
    out = capsys.readouterr().out
    assert "wrote" in out and "| lane_curvature | rad/m |" in out
    value = prior.main(["evaluate", *common])
    assert [v["drop"] for v in value] == [0.5] and (tmp_path / "evaluate.json").is_file()
    assert "recall of removed lanes" in capsys.readouterr().out


def test_cli_refuses_data_cut_at_another_range(carla_small, tmp_path):
    """A prior of half the BEV range is not scored on scenes cut at the paper's (its tokens would clip)."""
    half = BEVGrid(x_range=(-26.0, 26.0), y_range=(-16.0, 16.0), raster_size=(80, 128))
    module = PretrainModule("topogpt-debug", bev=half, tokenizer=dict(max_lanes=12))
    trainer = L.Trainer(logger=False, enable_progress_bar=False, enable_model_summary=False)
    trainer.strategy.connect(module)
    path = tmp_path / "half.ckpt"
    trainer.save_checkpoint(path)
    with pytest.raises(ValueError, match=r"stats.json config.scene x_range=\[-52.0, 52.0\]"):
        prior.main(["reconstruct", "--ckpt", str(path), "--data_dir", str(carla_small), "--limit", "2"])


def test_checkpoint_data_dir(ckpt, tmp_path):
    import torch

    assert prior.checkpoint_data_dir(str(ckpt)) == "data/carla"  # saved without a DataModule
    c = torch.load(ckpt, weights_only=True)
    c["datamodule_hyper_parameters"] = {"data_dir": ["data/carla_half", "data/av2"]}
    torch.save(c, tmp_path / "with_dm.ckpt")
    assert prior.checkpoint_data_dir(str(tmp_path / "with_dm.ckpt")) == "data/carla_half"


def test_wrong_checkpoints_are_named(tmp_path):
    import torch

    with pytest.raises(FileNotFoundError, match="checkpoint not found"):
        prior.load_prior(str(tmp_path / "nope.ckpt"))
    junk = tmp_path / "junk.ckpt"
    junk.write_text("not a checkpoint")
    # topogpt.checkpoints.load_checkpoint calls a text file "refused to load" (weights_only fails on it as on a
    # refused global); either way it is named and not loaded
    with pytest.raises(ValueError, match="junk.ckpt: (not a readable PyTorch checkpoint|refused to load)"):
        prior.load_prior(str(junk))
    bare = tmp_path / "bare.ckpt"
    torch.save({"state_dict": {}}, bare)
    with pytest.raises(ValueError, match="not a Lightning checkpoint.*hyper_parameters"):
        prior.load_prior(str(bare))
    other = tmp_path / "other.ckpt"
    torch.save(
        {"state_dict": {"net.w": torch.zeros(1)}, "hyper_parameters": {"lr": 1}, "pytorch-lightning_version": "2"},
        other,
    )
    with pytest.raises(ValueError, match="not a PretrainModule checkpoint"):
        prior.load_prior(str(other))


class _RunsCode:
    """Unpickling this runs `code` (what a malicious checkpoint does with `__reduce__`)."""

    def __init__(self, code: str):
        self.code = code

    def __reduce__(self):
        return (exec, (self.code,))


def test_checkpoints_whose_pickle_runs_code_are_refused(ckpt, tmp_path):
    """A checkpoint of a prior with a payload that writes a marker file on unpickling: every load in prior.py
    refuses it with an error naming the file, and the marker never appears (it would with weights_only=False)."""
    import torch

    marker = tmp_path / "marker"
    raw = torch.load(ckpt, weights_only=True)
    raw["hyper_parameters"]["payload"] = _RunsCode(f"open({str(marker)!r}, 'w').write('ran')")
    evil = tmp_path / "evil.ckpt"
    torch.save(raw, evil)
    with pytest.raises(ValueError, match=r"evil\.ckpt: refused to load: its pickle needs .*exec.*could run code"):
        prior.load_prior(str(evil))
    with pytest.raises(ValueError, match=r"evil\.ckpt: refused to load"):
        prior.checkpoint_data_dir(str(evil))
    with pytest.raises(ValueError, match=r"evil\.ckpt: refused to load"):
        prior.main(["reconstruct", "--ckpt", str(evil), "--limit", "1"])
    assert not marker.exists()
    torch.load(evil, weights_only=False)  # the payload is real: an unsafe load runs it
    assert marker.read_text() == "ran"


def test_load_prior_matches_lightning_and_upgrades_legacy_checkpoints(ckpt):
    """The safe load gives the module Lightning's own load gives, for a current and a legacy checkpoint."""
    import torch

    legacy = Path(__file__).parents[2] / "fixtures" / "legacy" / "main_job_small.ckpt"
    for path in (str(ckpt), str(legacy)):
        safe, plain = prior.load_prior(path), PretrainModule.load_from_checkpoint(path, map_location="cpu")
        a, b = safe.state_dict(), plain.state_dict()
        assert list(a) == list(b) and all(torch.equal(a[k], b[k]) for k in a)
        assert dict(safe.hparams) == dict(plain.hparams) and not safe.training
