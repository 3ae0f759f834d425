"""python -m topogpt.tools.view: a rerun recording of exported frames, read back entity by entity."""

from pathlib import Path

import numpy as np
import pytest

from topogpt.data.openlanev2.datamodule import OpenLaneV2Index
from topogpt.data.openlanev2.format import OpenLaneV2Error, submission, write_submission
from topogpt.data.scene.lane_graph import LaneGraph


@pytest.fixture(scope="module")
def exported(carla_small, tmp_path_factory):
    from topogpt.data.cameras.render import RenderConfig
    from topogpt.data.openlanev2.export import ExportConfig, export

    root = tmp_path_factory.mktemp("view_olv2")
    export(ExportConfig(data_dir=str(carla_small), output_dir=str(root), subset="A", splits={"val": "validation"},
                        scale=0.125, limit=3, frames_per_segment=3, render=RenderConfig(vehicles=(0, 0))))  # fmt: skip
    return root


def read_back(path):
    """{entity path: [(frame, record batch row as a dict)]} of a recording."""
    from rerun.chunk import RrdReader

    out = {}
    for chunk in RrdReader(str(path)).stream():
        batch = chunk.to_record_batch()
        batch = batch.select([n for n in batch.schema.names if n != "log_time"]).to_pydict()
        for r in range(chunk.num_rows):
            out.setdefault(chunk.entity_path, []).append({k: v[r] for k, v in batch.items()})
    return out


def test_view_records_cameras_lanes_edges_and_connections(exported, tmp_path):
    """Every frame: each camera's image with GT and predicted lanes projected, the BEV lanes with one arrow per edge,
    and the GT edges the prediction breaks or misses. The prediction of the busiest frame is its GT with one successor
    moved 1.2 m off its joint (still matched at 3 m, no longer connected) and another lane left out (its edges
    missed); the other frames are predicted by their GT."""
    import cv2

    from topogpt.data.cameras.rig import CameraRig
    from topogpt.metrics.connections import edge_status
    from topogpt.tools.view import main
    from topogpt.viz import projected_segments

    index = OpenLaneV2Index.read(exported, "A", "val")
    gts = [index.graph(i) for i in range(len(index))]
    i = max(range(len(gts)), key=lambda j: len(gts[j].edges))
    g = gts[i]
    a, b = (int(x) for x in g.edges[0])
    other = next(int(x) for e in g.edges for x in e if int(x) not in (a, b))
    lanes = g.lanes.copy()
    lanes[b] += np.float32([0.0, 1.2])
    pred = LaneGraph(lanes, g.edges, z=g.z, name=g.name).subset(np.arange(g.num_lanes) != other)
    sub = write_submission(tmp_path / "sub.pkl", submission([pred if j == i else gts[j] for j in range(len(gts))]))
    out = tmp_path / "view.rrd"
    bev = Path(__file__).resolve().parents[3] / "configs/data/bev/carla_half.yaml"
    assert main(["--data", str(exported), "--split", "val", "--pred", str(sub), "--frames", "3", "--scale", "0.5",
                 "--out", str(out), "--png", str(tmp_path / "bev.png"), "--bev", str(bev)]) == out  # fmt: skip
    assert cv2.imread(str(tmp_path / "bev.png")).shape == (4 * 80 + 4, 4 * (4 * 128 + 4), 3)  # 3 frames and a blank
    rec = read_back(out)
    order = sorted(range(len(index)), key=lambda j: "/".join(index.keys[j]))
    assert [r["TextLog:text"] for r in rec["/frame/name"]] == [["/".join(index.keys[j])] for j in order]
    for cam in index.cameras:
        assert [r["frame"] for r in rec[f"/cameras/{cam}/image"]] == [0, 1, 2]
        assert [r["frame"] for r in rec[f"/cameras/{cam}/pred"]] == [0, 1, 2]
    step = order.index(i)

    def row(entity):
        return rec[entity][step]

    assert len(row("/bev/gt/lanes")["LineStrips3D:strips"]) == g.num_lanes
    assert len(row("/bev/gt/edges")["Arrows3D:origins"]) == len(g.edges)
    assert len(row("/bev/pred/lanes")["LineStrips3D:strips"]) == g.num_lanes - 1
    status, ends = edge_status(pred, g)
    lost = [k for k, e in enumerate(g.edges) if other in e.tolist()]
    assert np.flatnonzero(status == 2).tolist() == lost and status[0] == 1
    broken = np.array(row("/bev/connections/broken")["Points3D:positions"])
    missed = np.array(row("/bev/connections/missed")["Points3D:positions"])
    assert len(broken) == (status == 1).sum() and len(missed) == len(lost)
    mid = (g.lanes[a, -1] + lanes[b, 0]) / 2  # the a -> b gap's middle
    assert np.abs(broken[:, :2] - mid).max(axis=1).min() < 1e-3
    np.testing.assert_allclose(missed[:, :2], g.lanes[g.edges[lost, 0], -1], atol=1e-4)
    # the frames predicted by their GT break nothing
    for j in (j for j in range(3) if j != step):
        assert not rec["/bev/connections/broken"][j]["Points3D:positions"]
    # the projected GT strips of a camera are the lane segments in front of it, in the scaled image
    hw = np.array([[round(x * 0.5) for x in cv2.imread(str(index.root / rel)).shape[:2]] for rel in index.images[i]])
    k = index.intrinsics[i].copy()
    k[:, :2] *= 0.5
    rig = CameraRig(index.cameras, hw, k, index.cam_to_ego[i])
    front = int(np.argmax([len(projected_segments(rig, c, g)) for c in range(len(index.cameras))]))
    strips = row(f"/cameras/{index.cameras[front]}/gt")["LineStrips2D:strips"]
    assert len(strips) == len(projected_segments(rig, front, g)) > 0
    assert row(f"/cameras/{index.cameras[front]}/image")["Image:format"] is not None


def test_view_refuses_a_submission_of_other_frames(exported, tmp_path):
    from topogpt.tools.view import write_view

    other = LaneGraph(np.zeros((0, 2, 2), np.float32), name="val/nowhere/0")
    sub = write_submission(tmp_path / "other.pkl", submission([other]))
    with pytest.raises(OpenLaneV2Error, match="no frame of"):
        write_view(exported, tmp_path / "v.rrd", pred=sub)
    with pytest.raises(ValueError, match="frames and every must be >= 1"):
        write_view(exported, tmp_path / "v.rrd", frames=0)
