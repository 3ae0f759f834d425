"""topogpt.metrics.connections: where GT edges are lost, on planted scenes."""

import numpy as np
import pytest

from topogpt.data.scene.lane_graph import LaneGraph
from topogpt.metrics.connections import GAP_BUCKETS, edge_gaps, edge_status, format_gaps

BIN = (0.8, 0.5)


def line(a, b, k=20):
    t = np.linspace(0.0, 1.0, k)[:, None]
    return (np.asarray(a, float) * (1 - t) + np.asarray(b, float) * t).astype(np.float32)


def fork():
    """A -> B and A -> C: a straight lane forking into a straight and a left-bending one."""
    lanes = np.stack([line((-20, 0), (0, 0)), line((0, 0), (20, 0)), line((0, 0), (20, 8))])
    return LaneGraph(lanes, np.array([[0, 1], [0, 2]]))


def test_connected_broken_and_missed_edges():
    gt = fork()
    shifted = gt.lanes.copy()
    shifted[2] += np.float32([0.8, 0.0])  # C starts one x bin off A's end: still matched, no longer connected
    pred = LaneGraph(shifted, np.array([[0, 1]]))
    status, ends = edge_status(pred, gt)
    assert status.tolist() == [0, 1]
    np.testing.assert_allclose(ends[1], [[0, 0], [0.8, 0]], atol=1e-6)
    only_a = LaneGraph(gt.lanes[:1], np.zeros((0, 2), np.int64))
    assert edge_status(only_a, gt)[0].tolist() == [2, 2] and np.isnan(edge_status(only_a, gt)[1]).all()
    g = edge_gaps([pred, gt, only_a], [gt, gt, gt], BIN)
    assert g["gt_edges"] == 6 and g["edges_matched"] == pytest.approx(4 / 6)
    assert g["edges_connected"] == pytest.approx(3 / 4)
    assert g["gap_0"] == pytest.approx(3 / 4) and g["gap_1"] == pytest.approx(1 / 4)
    assert sum(g[f"gap_{k}"] for k in GAP_BUCKETS) == pytest.approx(1.0)
    far = gt.lanes.copy()
    far[2] += np.float32([0.0, 2.0])  # 4 y bins off: the 3-4 bucket, and 2 m is still within the 3 m matching
    assert edge_gaps([LaneGraph(far, np.zeros((0, 2), np.int64))], [gt], BIN)["gap_3-4"] == pytest.approx(0.5)
    table = format_gaps([("prior", g)])
    assert "| prior | 6 | 66.7 | 75.0 |" in table
    with pytest.raises(ValueError, match="2 predictions for 1 targets"):
        edge_gaps([pred, gt], [gt], BIN)


def test_no_edges_no_lanes():
    empty = LaneGraph(np.zeros((0, 2, 2), np.float32), np.zeros((0, 2), np.int64))
    g = edge_gaps([empty], [fork()], BIN)
    assert g["gt_edges"] == 2 and g["edges_matched"] == 0 and np.isnan(g["edges_connected"])
    alone = LaneGraph(fork().lanes[:1], np.zeros((0, 2), np.int64))
    assert np.isnan(edge_gaps([alone], [alone], BIN)["edges_matched"])
