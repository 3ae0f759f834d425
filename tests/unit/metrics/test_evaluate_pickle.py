"""`python -m topogpt.evaluate` reads --gt / --pred pickles with a restricted unpickler: the devkit's formats load,
a pickle that would run code is refused (naming the file and the global) and runs nothing."""

from __future__ import annotations

import collections
import os
import pickle

import numpy as np
import pytest

from topogpt import evaluate as ev

TOKEN = ("val", "segment-0001", "315967376899927209")


class MakesMarker:
    """Unpickling this runs `touch <marker>`."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _lanes(n=3, k=11):
    x = np.linspace(0.0, 20.0, k, dtype=np.float32)
    return [np.stack([x, np.full(k, 3.5 * i, np.float32), np.zeros(k, np.float32)], axis=1) for i in range(n)]


def devkit_gt():
    """The devkit's collected GT pickle (`data_dict_subset_A_val.pkl`): tuple keys, numpy arrays."""
    lanes = _lanes()
    return {
        TOKEN: {
            "version": "v2.0",
            "segment_id": TOKEN[1],
            "timestamp": TOKEN[2],
            "annotation": {
                "lane_centerline": [
                    {"id": 100 + i, "points": p, "is_intersection_or_connector": False} for i, p in enumerate(lanes)
                ],
                "traffic_element": [],
                "topology_lclc": np.eye(3, k=1, dtype=np.int8),
                "topology_lcte": np.zeros((3, 0), np.int8),
            },
        }
    }


def devkit_submission():
    """A devkit submission: numpy points, numpy float32 confidences, float topology."""
    lanes = _lanes()
    return {
        "method": "fixture",
        "results": {
            TOKEN: {
                "predictions": {
                    "lane_centerline": [
                        {"id": i, "points": p, "confidence": np.float32(0.9)} for i, p in enumerate(lanes)
                    ],
                    "topology_lclc": np.eye(3, k=1, dtype=np.float32),
                }
            }
        },
    }


@pytest.mark.parametrize("protocol", [2, 4, 5])
def test_devkit_pickles_load_as_pickle_does(tmp_path, protocol):
    gt, pred = tmp_path / "gt.pkl", tmp_path / "results.pkl"
    gt.write_bytes(pickle.dumps(devkit_gt(), protocol=protocol))
    pred.write_bytes(pickle.dumps(devkit_submission(), protocol=protocol))
    for path in (gt, pred):
        got, want = ev.load_pickle(path), pickle.loads(path.read_bytes())
        assert repr(got) == repr(want)  # same types, dtypes and values (numpy arrays do not compare with ==)
    frames = ev.read_ground_truth(gt)
    method, preds = ev.read_predictions(pred)
    assert method == "fixture" and list(frames) == list(preds) == [TOKEN]
    assert ev.evaluate(frames, preds, progress=False)["M-R"] == pytest.approx(1.0)


def test_containers_beyond_dicts_and_lists_load(tmp_path):
    value = collections.OrderedDict(
        s={1, 2}, f=frozenset([3]), b=b"ab", c=complex(1, 2), d=collections.defaultdict(list, a=[1]), n=np.int64(7)
    )
    for protocol in range(pickle.HIGHEST_PROTOCOL + 1):
        path = tmp_path / f"p{protocol}.pkl"
        path.write_bytes(pickle.dumps(value, protocol=protocol))
        assert ev.load_pickle(path) == value


@pytest.mark.parametrize("which", ["--gt", "--pred"])
def test_a_pickle_that_would_run_code_is_refused(tmp_path, capsys, which):
    marker = tmp_path / "marker"
    gt, pred = tmp_path / "gt.pkl", tmp_path / "results.pkl"
    gt.write_bytes(pickle.dumps(devkit_gt()))
    sub = devkit_submission()
    if which == "--gt":
        gt.write_bytes(pickle.dumps({TOKEN: {"annotation": MakesMarker(marker)}}))
    else:
        sub["results"][TOKEN]["predictions"]["topology_lclc"] = MakesMarker(marker)
    pred.write_bytes(pickle.dumps(sub))
    assert ev.main(["--gt", str(gt), "--pred", str(pred), "--no-progress"]) == 2
    err = capsys.readouterr().err
    bad = gt if which == "--gt" else pred
    assert f"error: {bad}: refused to unpickle global posix.system" in err
    assert not marker.exists()


@pytest.mark.parametrize("target", ["builtins.eval", "builtins.getattr", "numpy.load", "subprocess.Popen"])
def test_other_globals_are_refused_by_name(tmp_path, target):
    module, name = target.rsplit(".", 1)
    path = tmp_path / "x.pkl"
    path.write_bytes(b"\x80\x04c" + f"{module}\n{name}\n".encode() + b".")  # PROTO 4, GLOBAL, STOP
    with pytest.raises(ev.EvaluationInputError, match=rf"{path}: refused to unpickle global {target}:"):
        ev.load_pickle(path)
