"""The `cgnet_reference` / `cgnet_nuscenes` presets equal CGNet's evaluator code, per frame and metric.

Fixture: tests/fixtures/cgnet/frames.npz, written by `cgnet_oracle.py` (see its docstring to
reproduce it), which ran CGNet's own `GraphEvaluator(radius=5, interp_dist=2.5, prop_dist=80,
gmode='direct')` on the graphs of CGNet's own GT builder and decoder, on frames of
`metric_frames.box_frames`: roads over the OpenLane-V2 box (x +-50 m, y +-25 m) and beyond, with forks,
merges and perturbed predictions. Frames flagged `crop` were scored after CGNet's nuScenes crop
(preset `cgnet_nuscenes`), the others without (`cgnet_reference`). Tolerance: 1e-6 for every metric,
except APLS on cropped frames (see `test_cropped_apls_is_close_to_cgnet`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from topogpt.data.scene.lane_graph import LaneGraph
from topogpt.metrics.functional import point_level as pl

FIXTURE = Path(__file__).resolve().parents[2] / "fixtures" / "cgnet" / "frames.npz"
TOL = 1e-6


def load_fixture(path: Path = FIXTURE) -> tuple[list[tuple[LaneGraph, LaneGraph, bool]], np.ndarray, np.ndarray]:
    """([(pred, gt, crop)], CGNet's values (F, 6), geo_error (F,)) of the fixture."""
    d = np.load(path)

    def split(lanes, lane_count, edges, edge_count):
        lo = np.concatenate([[0], np.cumsum(lane_count)])
        eo = np.concatenate([[0], np.cumsum(edge_count)])
        return [(lanes[lo[i] : lo[i + 1]], edges[eo[i] : eo[i + 1]].astype(np.int64)) for i in range(len(lane_count))]

    gts = split(d["gt_lanes"], d["gt_lane_count"], d["gt_edges"], d["gt_edge_count"])
    preds = split(d["pred_lanes"], d["pred_lane_count"], d["pred_edges"], d["pred_edge_count"])
    frames = [
        (LaneGraph(pl_, pe, name=f"pred {i}"), LaneGraph(gl, ge, name=f"gt {i}"), bool(c))
        for i, ((gl, ge), (pl_, pe), c) in enumerate(zip(gts, preds, d["crop"], strict=True))
    ]
    return frames, d["values"], d["geo_error"]


def score(frames) -> np.ndarray:
    """Our values (F, 6) of the fixture frames with the matching preset."""
    cfgs = {c: pl.resolve_config("cgnet_nuscenes" if c else "cgnet_reference") for c in (False, True)}
    return np.array([pl.point_level_frame(p, t, cfgs[c]) for p, t, c in frames])


@pytest.fixture(scope="module")
def compared():
    if not FIXTURE.exists():
        pytest.skip(f"{FIXTURE} not written yet: python tests/unit/metrics/cgnet_oracle.py --cgnet <CGNet checkout>")
    frames, want, geo_error = load_fixture()
    return frames, score(frames), want, geo_error


def test_fixture_covers_the_box_forks_and_merges(compared):
    frames, _, want, _ = compared
    crop = np.array([c for _, _, c in frames])
    assert (~crop).sum() >= 200 and crop.sum() >= 20
    pts = np.concatenate([np.abs(t.lanes).reshape(-1, 2) for _, t, c in frames if not c])
    assert (pts[:, 0] > 50).mean() > 0.01 and (pts[:, 1] > 25).mean() > 0.01  # to the box edge and beyond
    assert np.isfinite(want[:, 1]).sum() >= 100  # SDA defined: GT forks / merges
    assert np.isfinite(want[:, 4]).sum() >= 50  # JT-F1 defined: GT split points in the window


@pytest.mark.parametrize("metric", range(len(pl.POINT_METRICS)), ids=pl.POINT_METRICS)
def test_presets_equal_cgnet_per_frame(compared, metric):
    frames, got, want, _ = compared
    crop = np.array([c for _, _, c in frames])
    rows = ~crop if pl.POINT_METRICS[metric] == "APLS" else np.ones(len(frames), bool)
    g, w = got[rows, metric], want[rows, metric]
    np.testing.assert_array_equal(np.isnan(g), np.isnan(w))  # NaN where CGNet has NaN
    ok = ~np.isnan(w)
    bad = np.flatnonzero(ok)[np.abs(g[ok] - w[ok]) > TOL]
    assert len(bad) == 0, f"{pl.POINT_METRICS[metric]}: frames {bad[:10].tolist()} differ: {g[bad[:5]]} vs {w[bad[:5]]}"


# With the nuScenes crop, lanes clamped onto the patch border overlap, and a point on the border is
# at distance 0 from several edges: CGNet's insertion takes the first of them in networkx's edge
# order (changed by every split and rename), which `cgnet_nuscenes` does not replay. Measured
# 2026-12-17: 38 of the 40 cropped frames differ, 24 by more than 0.01, median 0.013, worst 0.143.
# Strict: this fails as a reminder once they agree.
@pytest.mark.xfail(strict=True, reason="cgnet_nuscenes APLS: ties on overlapping border edges (docs/metrics.md)")
def test_cropped_apls_equals_cgnet(compared):
    frames, got, want, _ = compared
    crop = np.array([c for _, _, c in frames])
    np.testing.assert_allclose(got[crop, 5], want[crop, 5], atol=TOL, rtol=0)


def test_cropped_apls_is_close_to_cgnet(compared):
    frames, got, want, _ = compared
    crop = np.array([c for _, _, c in frames])
    diff = np.abs(got[crop, 5] - want[crop, 5])
    assert np.median(diff) < 0.03 and diff.max() < 0.2, np.sort(diff)[-5:]


def test_frames_where_cgnet_raises_are_nan(compared):
    # CGNet's topoMetric divides by zero with predicted but no GT nodes in the window; we give NaN
    _, got, _, geo_error = compared
    assert np.isnan(got[geo_error, 2:5]).all()
