"""`python -m topogpt.evaluate`: OpenLane-V2 ground truth + devkit submissions -> Table 1 numbers.

Fixtures are written by the tests in the real layouts: per-frame info JSON under
`<root>/<split>/<segment_id>/info/<timestamp>.json`, the devkit's collected pickle keyed by
(split, segment_id, timestamp), and submissions as pickle (tuple tokens, numpy arrays) and JSON.
"""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest
from metric_frames import make_gt, make_road, to_graph

from topogpt import evaluate as ev
from topogpt.metrics.functional import lane_level_metrics, point_level_metrics
from topogpt.metrics.functional.point_level import POINT_METRICS

TOKENS = [
    ("val", "segment-0001", "315967376899927209"),
    ("val", "segment-0001", "315967376949927221"),
    ("val", "segment-0042", "315969905249927206"),
]


def _gt_frames(seed=0):
    rng = np.random.default_rng(seed)
    out = {}
    for tok in TOKENS:
        lanes, topo = make_gt(rng, k=11, roads=2)
        out[tok] = (lanes.astype(np.float32), topo.astype(np.int8))
    return out


def write_gt_root(root, frames):
    for (split, seg, ts), (lanes, topo) in frames.items():
        d = root / split / seg / "info"
        d.mkdir(parents=True, exist_ok=True)
        info = {
            "version": "v2.0",
            "segment_id": seg,
            "meta_data": {"source": "fixture"},
            "timestamp": ts,
            "annotation": {
                "lane_centerline": [
                    {"id": 100 + i, "points": lane.tolist(), "is_intersection_or_connector": bool(i % 2)}
                    for i, lane in enumerate(lanes)
                ],
                "traffic_element": [],
                "topology_lclc": topo.tolist(),
                "topology_lcte": np.zeros((len(lanes), 0), np.int8).tolist(),
            },
        }
        (d / f"{ts}.json").write_text(json.dumps(info))
    return root


def write_gt_pickle(path, frames):
    data = {
        tok: {
            "annotation": {
                "lane_centerline": [
                    {"id": 100 + i, "points": lane, "is_intersection_or_connector": False}
                    for i, lane in enumerate(lanes)
                ],
                "traffic_element": [],
                "topology_lclc": topo,
                "topology_lcte": np.zeros((len(lanes), 0), np.int8),
            }
        }
        for tok, (lanes, topo) in frames.items()
    }
    path.write_bytes(pickle.dumps(data))
    return path


def submission(frames, fp_conf=None, seed=1):
    """Perfect predictions (confidence 0.9), plus 3 false lanes per frame at `fp_conf` if given."""
    rng = np.random.default_rng(seed)
    results = {}
    for tok, (lanes, topo) in frames.items():
        lanes, topo = lanes.astype(np.float64), topo.astype(np.float64)
        conf = np.full(len(lanes), 0.9)
        if fp_conf is not None:
            road, _ = make_road(rng, 11)
            extra = road[:3] + np.array([40.0, 0.0, 0.0])
            lanes = np.concatenate([lanes, extra])
            conf = np.concatenate([conf, np.full(len(extra), fp_conf)])
            topo = np.pad(topo, ((0, len(extra)), (0, len(extra))))
        results[tok] = {
            "predictions": {
                "lane_centerline": [
                    {"id": 1000 + i, "points": p, "confidence": float(c)}
                    for i, (p, c) in enumerate(zip(lanes, conf, strict=True))
                ],
                "traffic_element": [],
                "topology_lclc": topo,
                "topology_lcte": np.zeros((len(lanes), 0)),
            }
        }
    return {"method": "FixtureNet", "authors": ["a"], "e-mail": "a@b.c", "results": results}


def to_json_submission(sub):
    out = {"method": sub["method"], "results": {}}
    for tok, v in sub["results"].items():
        p = v["predictions"]
        out["results"]["/".join(tok)] = {
            "predictions": {
                "lane_centerline": [
                    {"id": lane["id"], "points": np.asarray(lane["points"]).tolist(), "confidence": lane["confidence"]}
                    for lane in p["lane_centerline"]
                ],
                "topology_lclc": np.asarray(p["topology_lclc"]).tolist(),
            }
        }
    return out


@pytest.fixture
def gt_frames():
    return _gt_frames()


def test_perfect_submission_scores_100(tmp_path, gt_frames, capsys):
    root = write_gt_root(tmp_path / "OpenLane-V2", gt_frames)
    pred = tmp_path / "results.pkl"
    pred.write_bytes(pickle.dumps(submission(gt_frames)))
    out = tmp_path / "out.json"
    assert ev.main(["--gt", str(root), "--pred", str(pred), "--json", str(out), "--no-progress"]) == 0
    table = capsys.readouterr().out
    assert "M-P" in table and "APLS" in table and "FixtureNet" in table and "3 frames" in table
    res = json.loads(out.read_text())
    assert res["frames"] == 3 and res["method"] == "FixtureNet"
    for k in ("M-P", "M-R", "M-T", "G-IoU", "G-F1", "T-F1", "APLS"):
        assert res[k] == pytest.approx(1.0), k
    assert "100.0" in table


def test_frames_predicted_scores_a_split_of_ones_own(tmp_path, gt_frames, capsys):
    """A submission of some of the root's frames (a geographic split's validation) fails against the whole root, and
    scores those frames alone with --frames predicted."""
    root = write_gt_root(tmp_path / "OpenLane-V2", gt_frames)
    sub = submission(gt_frames)
    del sub["results"][TOKENS[0]]
    pred = tmp_path / "results.pkl"
    pred.write_bytes(pickle.dumps(sub))
    assert ev.main(["--gt", str(root), "--pred", str(pred), "--no-progress"]) == 2
    assert "no prediction for 1 GT frame(s)" in capsys.readouterr().err
    out = tmp_path / "out.json"
    assert ev.main(["--gt", str(root), "--pred", str(pred), "--json", str(out), "--no-progress", "--frames",
                    "predicted"]) == 0  # fmt: skip
    assert "scoring the 2 of 3 GT frames" in capsys.readouterr().out
    res = json.loads(out.read_text())
    assert res["frames"] == 2 and res["M-R"] == pytest.approx(1.0)


def test_best_f1_operating_point_drops_low_confidence_false_lanes(tmp_path, gt_frames):
    gt = write_gt_pickle(tmp_path / "data_dict_subset_A_val.pkl", gt_frames)
    pred = tmp_path / "results.pkl"
    pred.write_bytes(pickle.dumps(submission(gt_frames, fp_conf=0.2)))
    g = ev.read_ground_truth(gt)
    method, p = ev.read_predictions(pred)
    scored = ev.evaluate(g, p, progress=False)
    assert scored["scored"] and scored["cutoff"] == pytest.approx(0.9)
    assert scored["M-P"] == pytest.approx(1.0) and scored["M-R"] == pytest.approx(1.0)
    assert scored["G-F1"] == pytest.approx(1.0)
    # score-free: the false lanes count against precision and the point-level graph
    _, p_free = ev.read_predictions(pred, score_free=True)
    free = ev.evaluate(g, p_free, progress=False)
    n_gt = sum(len(lanes) for lanes, _ in gt_frames.values())
    assert free["M-P"] == pytest.approx(n_gt / (n_gt + 9)) and free["M-R"] == pytest.approx(1.0)
    assert free["G-F1"] < 1.0
    # the same numbers as the functional metrics on LaneGraphs of the kept / all lanes
    targets = [to_graph(lanes.astype(np.float64), topo) for lanes, topo in gt_frames.values()]
    preds = [
        to_graph(
            np.stack([lane["points"] for lane in v["predictions"]["lane_centerline"]]),
            v["predictions"]["topology_lclc"],
        )
        for v in submission(gt_frames, fp_conf=0.2)["results"].values()
    ]
    want = point_level_metrics(preds, targets)
    for k in POINT_METRICS:
        np.testing.assert_allclose(free[k], want[k], rtol=1e-6, equal_nan=True)
    np.testing.assert_allclose(free["M-P"], lane_level_metrics(preds, targets, scored=False)["M-P"], rtol=1e-6)


def test_gt_root_pickle_and_json_submission_agree(tmp_path, gt_frames):
    root = write_gt_root(tmp_path / "root", gt_frames)
    pkl = write_gt_pickle(tmp_path / "gt.pkl", gt_frames)
    sub = submission(gt_frames, fp_conf=0.5)
    (tmp_path / "r.pkl").write_bytes(pickle.dumps(sub))
    (tmp_path / "r.json").write_text(json.dumps(to_json_submission(sub)))
    a = ev.evaluate(ev.read_ground_truth(root), ev.read_predictions(tmp_path / "r.pkl")[1], progress=False)
    b = ev.evaluate(ev.read_ground_truth(pkl), ev.read_predictions(tmp_path / "r.json")[1], progress=False)
    for k in ("M-P", "M-R", "M-T", *POINT_METRICS):
        np.testing.assert_allclose(a[k], b[k], rtol=1e-12, equal_nan=True)


def test_mixed_point_counts_are_resampled(tmp_path, gt_frames):
    sub = submission(gt_frames)
    lane = sub["results"][TOKENS[0]]["predictions"]["lane_centerline"][0]
    lane["points"] = np.concatenate([lane["points"][:1] - 0.5, lane["points"]])  # 12 points, the others 11
    path = tmp_path / "r.pkl"
    path.write_bytes(pickle.dumps(sub))
    _, p = ev.read_predictions(path)
    assert p[TOKENS[0]].points.shape[1:] == (11, 3) and p[TOKENS[1]].points.shape[1:] == (11, 3)
    first = p[TOKENS[0]].points[0]
    np.testing.assert_allclose(first[0], lane["points"][0]) and np.testing.assert_allclose(
        first[-1], lane["points"][-1]
    )
    res = ev.evaluate(ev.read_ground_truth(write_gt_pickle(tmp_path / "gt.pkl", gt_frames)), p, progress=False)
    assert 0.9 < res["M-R"] <= 1.0


def _expect_error(tmp_path, capsys, gt, sub, *needles):
    path = tmp_path / "bad.pkl"
    path.write_bytes(pickle.dumps(sub))
    assert ev.main(["--gt", str(gt), "--pred", str(path), "--no-progress"]) == 2
    err = capsys.readouterr().err
    for n in (str(path), *needles):
        assert n in err, (n, err)


def test_malformed_inputs_name_file_and_field(tmp_path, gt_frames, capsys):
    gt = write_gt_pickle(tmp_path / "gt.pkl", gt_frames)
    sub = submission(gt_frames)
    del sub["results"][TOKENS[1]]
    _expect_error(tmp_path, capsys, gt, sub, "no prediction", TOKENS[1][2])

    sub = submission(gt_frames)
    p = sub["results"][TOKENS[0]]["predictions"]
    p["topology_lclc"] = p["topology_lclc"][:-1]
    _expect_error(tmp_path, capsys, gt, sub, "topology_lclc", "expected shape")

    sub = submission(gt_frames)
    sub["results"][TOKENS[2]]["predictions"]["lane_centerline"][3]["points"][2, 1] = np.nan
    _expect_error(tmp_path, capsys, gt, sub, "lane_centerline[3].points", "NaN")

    sub = submission(gt_frames)
    sub["results"][TOKENS[2]]["predictions"]["lane_centerline"][1]["points"] = np.zeros((11, 2))
    _expect_error(tmp_path, capsys, gt, sub, "lane_centerline[1].points", "(11, 2)")

    sub = submission(gt_frames)
    del sub["results"][TOKENS[0]]["predictions"]["lane_centerline"][0]["confidence"]
    _expect_error(tmp_path, capsys, gt, sub, "lane_centerline[0].confidence")

    _expect_error(tmp_path, capsys, gt, {"method": "x"}, "'results'")

    empty = tmp_path / "empty_root"
    empty.mkdir()
    assert ev.main(["--gt", str(empty), "--pred", str(tmp_path / "bad.pkl"), "--no-progress"]) == 2
    assert "info/<timestamp>.json" in capsys.readouterr().err


def test_malformed_ground_truth_names_file_and_field(tmp_path, gt_frames, capsys):
    root = write_gt_root(tmp_path / "root", gt_frames)
    split, seg, ts = TOKENS[1]
    f = root / split / seg / "info" / f"{ts}.json"
    info = json.loads(f.read_text())
    info["annotation"]["topology_lclc"] = [[0.0]]
    f.write_text(json.dumps(info))
    (tmp_path / "r.pkl").write_bytes(pickle.dumps(submission(gt_frames)))
    assert ev.main(["--gt", str(root), "--pred", str(tmp_path / "r.pkl"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert str(f) in err and "annotation.topology_lclc" in err


def test_split_folder_and_tuple_string_tokens(tmp_path, gt_frames):
    root = write_gt_root(tmp_path / "root", gt_frames)
    sub = to_json_submission(submission(gt_frames))
    sub["results"] = {str(tuple(k.split("/"))): v for k, v in sub["results"].items()}  # "('val', 'seg', 'ts')"
    (tmp_path / "r.json").write_text(json.dumps(sub))
    res = ev.evaluate(ev.read_ground_truth(root / "val"), ev.read_predictions(tmp_path / "r.json")[1], progress=False)
    assert res["frames"] == 3 and res["M-R"] == pytest.approx(1.0)


def test_lane_level_of_files_equals_devkit(tmp_path, gt_frames, devkit_missing):
    import devkit_oracle
    from metric_frames import perturb

    kit, why = devkit_oracle.load_devkit()
    if kit is None:
        devkit_missing(why)  # skip, or fail where TOPOGPT_REQUIRE_DEVKIT=1 (CI)
    rng = np.random.default_rng(5)
    sub = submission(gt_frames)
    for tok, (lanes, topo) in gt_frames.items():
        pl, pt = perturb(rng, lanes.astype(np.float64), topo.astype(np.float64), k=11, strength=1.0)
        sub["results"][tok]["predictions"]["lane_centerline"] = [
            {"id": i, "points": p, "confidence": float(c)}
            for i, (p, c) in enumerate(zip(pl, rng.random(len(pl)), strict=True))
        ]
        sub["results"][tok]["predictions"]["topology_lclc"] = pt
    gt = write_gt_pickle(tmp_path / "gt.pkl", gt_frames)
    (tmp_path / "r.pkl").write_bytes(pickle.dumps(sub))
    res = ev.evaluate(ev.read_ground_truth(gt), ev.read_predictions(tmp_path / "r.pkl")[1], progress=False)
    raw_gt = pickle.loads(gt.read_bytes())
    gts = {k: v["annotation"] for k, v in raw_gt.items()}
    preds = {k: v["predictions"] for k, v in pickle.loads((tmp_path / "r.pkl").read_bytes())["results"].items()}
    want = devkit_oracle.devkit_lane_metrics(kit, gts, preds)  # as shipped (float32)
    assert res["DET_l"] == pytest.approx(want["DET_l"], abs=1e-6)
    assert res["M-R"] <= max(want["tp"].values()) / want["n_gt"] + 1e-12
    # TOP_ll: binary edge confidences tie, which the shipped devkit orders by quicksort; the pinned
    # devkit (stable argsort, float64) is exact (see test_lane_level_devkit.py)
    preds = {k: v["predictions"] for k, v in pickle.loads((tmp_path / "r.pkl").read_bytes())["results"].items()}
    pinned = devkit_oracle.devkit_lane_metrics(devkit_oracle.devkit_pinned(True), gts, preds)
    assert res["TOP_ll"] == pytest.approx(pinned["TOP_ll"], abs=1e-9)
    assert res["DET_l"] == pytest.approx(pinned["DET_l"], abs=1e-9)
