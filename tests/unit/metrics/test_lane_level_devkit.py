"""Lane level against the OpenLane-V2 devkit (openlanev2==2.1.0) on 240 random frames of each kind.

Frames (`metric_frames.py`), perturbed by dropped, jittered, split, reversed and added lanes, flipped
edges and shuffled order:
- `carla`: real scenes of the prepared CARLA towns (the `carla_small` shards: Town01 + Town02,
  merged Lanelet2 lanes, forks and merges as the maps have them);
- `synthetic`: curved multi-lane roads with forks and merges, placed anywhere in the BEV box.

Exactness: M-P, M-R, P@t, R@t and every match agree exactly with the devkit as shipped. M-T (TOP_ll)
and DET_l agree to 1e-9 with the devkit whose float32 is promoted to float64 and whose argsort is
stable (`devkit.devkit_pinned`), and to float32 resolution with float32 kept. The unpinned devkit's
TOP_ll depends on how this machine's quicksort orders equal edge confidences, so it is not compared.
"""

from __future__ import annotations

import devkit_oracle as devkit
import metric_frames as frames
import numpy as np
import pytest

from topogpt.metrics.functional.lane_level import (
    THRESHOLDS,
    lane_frame_record,
    lane_level_compute,
    lane_level_metrics,
    lane_points_3d,
)

EV, WHY = devkit.load_devkit()
pytestmark = pytest.mark.devkit(WHY)  # skips without the devkit, fails where TOPOGPT_REQUIRE_DEVKIT=1 (CI)

N_FRAMES = 240


def carla_scenes(root):
    """Every scene of the prepared CARLA splits under root, as LaneGraphs."""
    from topogpt.tools.prior import load_scenes

    return load_scenes(root, "train", None) + load_scenes(root, "validation", None)


@pytest.fixture(scope="module", params=["carla", "synthetic"])
def data(request):
    if request.param == "carla":
        scenes = carla_scenes(request.getfixturevalue("carla_small"))
        pairs = frames.carla_pairs(scenes, seed=123, n=N_FRAMES)
    else:
        pairs = frames.make_pairs(seed=123, n=N_FRAMES)
    graphs = [(frames.to_graph(pl, pt), frames.to_graph(gl, gt)) for gl, gt, pl, pt in pairs]
    rng = np.random.default_rng(7)
    n_pred = sum(p.num_lanes for p, _ in graphs)
    conf = rng.permutation(n_pred) / n_pred + 1e-3  # distinct over all frames: the devkit ranks them all
    off, scored = 0, []
    for p, t in graphs:
        scored.append((p.replace(scores=conf[off : off + p.num_lanes]), t))
        off += p.num_lanes
    return graphs, scored


def _devkit_inputs(graphs):
    gts = [lane_points_3d(t) for _, t in graphs]
    preds = [lane_points_3d(p) for p, _ in graphs]
    conf = [np.ones(p.num_lanes) if p.scores is None else p.scores.astype(np.float64) for p, _ in graphs]
    return devkit.devkit_frames(
        gts, [t.adjacency() for _, t in graphs], preds, [p.adjacency() for p, _ in graphs], conf
    )


def _ours(graphs, scored):
    recs = [
        lane_frame_record(
            lane_points_3d(t), t.adjacency(), lane_points_3d(p), p.adjacency(), p.scores if scored else None
        )
        for p, t in graphs
    ]
    return recs, lane_level_compute(recs, THRESHOLDS, scored)


def test_frames_are_varied(data):
    graphs, _ = data
    print(f"{len(graphs)} frames, {np.mean([t.num_lanes for _, t in graphs]):.1f} GT lanes per frame")
    assert len(graphs) >= 200
    assert np.mean([t.num_lanes for _, t in graphs]) > 8
    assert sum(len(t.edges) for _, t in graphs) > 5 * len(graphs)
    assert sum(p.num_lanes != t.num_lanes for p, t in graphs) > len(graphs) // 2


@pytest.mark.parametrize("scored", [False, True], ids=["score-free", "scored"])
def test_matches_and_counts_equal_devkit(data, scored):
    graphs = data[1] if scored else data[0]
    gts, preds = _devkit_inputs(graphs)
    ref = devkit.devkit_lane_metrics(EV, gts, preds)  # the devkit as shipped
    recs, _ = _ours(graphs, scored)
    for ti, t in enumerate(THRESHOLDS):
        for rec, m in zip(recs, ref["matches"][t], strict=False):
            np.testing.assert_array_equal(rec.match[ti], np.where(np.isnan(m), -1, m).astype(np.int64))
    out = lane_level_metrics([p for p, _ in graphs], [t for _, t in graphs], scored=scored)
    if scored:  # the devkit's counts use every prediction: the lowest cut-off of our PR curve
        _, mp, mr = out["PR-curve"][-1]
    else:
        mp, mr = out["M-P"], out["M-R"]
    assert mp == pytest.approx(np.mean([ref["tp"][t] / ref["n_pred"] for t in THRESHOLDS]), abs=1e-9)
    assert mr == pytest.approx(np.mean([ref["tp"][t] / ref["n_gt"] for t in THRESHOLDS]), abs=1e-9)
    if not scored:
        for t in THRESHOLDS:
            assert out[f"P@{t}"] == pytest.approx(ref["tp"][t] / ref["n_pred"], abs=1e-9)
            assert out[f"R@{t}"] == pytest.approx(ref["tp"][t] / ref["n_gt"], abs=1e-9)


@pytest.mark.parametrize("scored", [False, True], ids=["score-free", "scored"])
def test_topology_and_detection_equal_pinned_devkit(data, scored):
    graphs = data[1] if scored else data[0]
    _, out = _ours(graphs, scored)
    top = out["TOP_ll"] if scored else out["M-T"]
    for float64, tol in ((True, 1e-9), (False, 1e-6)):
        gts, preds = _devkit_inputs(graphs)
        ref = devkit.devkit_lane_metrics(devkit.devkit_pinned(float64), gts, preds)
        assert top == pytest.approx(ref["TOP_ll"], abs=tol)
        if scored:
            assert out["DET_l"] == pytest.approx(ref["DET_l"], abs=tol if float64 else 1e-6)
    if scored:  # DET_l as shipped (distinct confidences: no ties to order)
        gts, preds = _devkit_inputs(graphs)
        assert out["DET_l"] == pytest.approx(devkit.devkit_lane_metrics(EV, gts, preds)["DET_l"], abs=1e-6)


def test_scored_operating_point_equals_devkit_on_kept_lanes(data):
    """M-T / M-P / M-R at the best-F1 cut-off = the devkit run on the predictions above the cut-off."""
    graphs = data[1]
    out = lane_level_metrics([p for p, _ in graphs], [t for _, t in graphs])
    cut = out["cutoff"]
    kept = [(p.subset(p.scores >= cut), t) for p, t in graphs]
    gts, preds = _devkit_inputs(kept)
    ref = devkit.devkit_lane_metrics(devkit.devkit_pinned(True), gts, preds)
    assert out["M-T"] == pytest.approx(ref["TOP_ll"], abs=1e-9)
    assert out["M-P"] == pytest.approx(np.mean([ref["tp"][t] / ref["n_pred"] for t in THRESHOLDS]), abs=1e-9)
    assert out["M-R"] == pytest.approx(np.mean([ref["tp"][t] / ref["n_gt"] for t in THRESHOLDS]), abs=1e-9)
    assert out["F1"] == pytest.approx(2 * out["M-P"] * out["M-R"] / (out["M-P"] + out["M-R"]), abs=1e-12)


def test_distance_matrix_equals_devkit_pairwise(data):
    from topogpt.metrics.functional.lane_level import lane_distance_matrix

    dist = EV.distance_module
    for p, t in data[0][:40]:
        g, q = lane_points_3d(t), lane_points_3d(p)
        mask = dist.pairwise(list(g), list(q), dist.chamfer_distance, relax=True) < 3.0
        ref = dist.pairwise(list(g), list(q), dist.frechet_distance, mask=mask, relax=True)
        np.testing.assert_allclose(lane_distance_matrix(g, q), ref, rtol=0, atol=1e-12)
