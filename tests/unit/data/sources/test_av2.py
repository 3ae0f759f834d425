import json

import numpy as np
import pytest

from topogpt.data.merge import merge_lanes, non_branching_joints
from topogpt.data.sources.av2 import midline, read_av2


def pts(xy, z=0.0):
    return [{"x": float(x), "y": float(y), "z": z} for x, y in xy]


def segment(i, left, right, succ=(), pred=(), inter=False, lane_type="VEHICLE"):
    return {
        "id": i,
        "is_intersection": inter,
        "lane_type": lane_type,
        "left_lane_boundary": pts(left),
        "left_lane_mark_type": "DASHED_WHITE",
        "right_lane_boundary": pts(right),
        "right_lane_mark_type": "SOLID_YELLOW",
        "successors": list(succ),
        "predecessors": list(pred),
        "right_neighbor_id": None,
        "left_neighbor_id": None,
    }


def write_av2(path, segments):
    data = {
        "pedestrian_crossings": {},
        "lane_segments": {str(s["id"]): s for s in segments},
        "drivable_areas": {},
    }
    path.write_text(json.dumps(data))
    return path


def fixture_segments():
    a = segment(10, [[0, 1.8], [10, 1.8]], [[0, -1.8], [5, -1.8], [10, -1.8]], succ=[11, 12])
    b = segment(11, [[10, 1.8], [20, 1.8]], [[10, -1.8], [20, -1.8]], pred=[10], succ=[13])
    c = segment(12, [[10, 1.8], [15, 6], [20, 10]], [[10, -1.8], [17, 3], [22, 7]], pred=[10], inter=True)
    d = segment(13, [[20, 1.8], [30, 1.8]], [[20, -1.8], [30, -1.8]], pred=[11], succ=[999])  # 999: outside the archive
    bike = segment(14, [[0, 5], [10, 5]], [[0, 4], [10, 4]], lane_type="BIKE")
    return [a, b, c, d, bike]


def test_read_fixture(tmp_path):
    p = write_av2(tmp_path / "log_map_archive_abc123.json", fixture_segments())
    m = read_av2(p)
    assert m.name == "abc123" and m.source == "av2"
    assert sorted(m.ids.tolist()) == [10, 11, 12, 13]
    idx = {int(i): k for k, i in enumerate(m.ids)}
    assert {(int(m.ids[u]), int(m.ids[v])) for u, v in m.edges} == {(10, 11), (10, 12), (11, 13)}
    np.testing.assert_allclose(m.lanes[idx[10]], [[0, 0], [5, 0], [10, 0]])  # both bounds resampled to 3, averaged
    assert m.left_marks[idx[10]] == "DASHED_WHITE" and m.right_marks[idx[10]] == "SOLID_YELLOW"
    assert m.is_intersection[idx[12]] and not m.is_intersection[idx[10]]
    assert m.skips == {"other_lane_types": 1, "dangling_successors": 1}
    g = merge_lanes(m)
    assert g.num_lanes == 3  # 10 | 11+13 | 12
    assert len(non_branching_joints(g)) == 0


def test_midline_uneven_counts():
    left = np.array([[0, 2], [10, 2]], float)
    right = np.array([[0, -2], [2, -2], [4, -2], [10, -2]], float)
    c = midline(left, right)
    assert len(c) == 4
    np.testing.assert_allclose(c[:, 1], 0.0)
    np.testing.assert_allclose(c[[0, -1], 0], [0, 10])


def test_truncated_json(tmp_path):
    p = tmp_path / "log_map_archive_x.json"
    p.write_text(json.dumps({"lane_segments": {}})[:-3])
    with pytest.raises(ValueError, match="log_map_archive_x.json.*not valid JSON"):
        read_av2(p)


def test_missing_field_names_lane(tmp_path):
    segs = fixture_segments()
    del segs[1]["right_lane_boundary"]
    p = write_av2(tmp_path / "log_map_archive_y.json", segs)
    with pytest.raises(ValueError, match=r"lane_segments\[11\].*right_lane_boundary"):
        read_av2(p)


def test_nan_and_short_lanes_are_counted(tmp_path):
    segs = fixture_segments()
    segs[2]["left_lane_boundary"][1]["x"] = float("nan")
    segs[3]["left_lane_boundary"] = segs[3]["left_lane_boundary"][:1]
    p = write_av2(tmp_path / "log_map_archive_z.json", segs)
    m = read_av2(p)
    assert sorted(m.ids.tolist()) == [10, 11]
    assert m.skips["nonfinite_polylines"] == 1 and m.skips["short_polylines"] == 1


def test_no_lane_segments(tmp_path):
    p = tmp_path / "log_map_archive_w.json"
    p.write_text(json.dumps({"drivable_areas": {}}))
    with pytest.raises(ValueError, match="lane_segments"):
        read_av2(p)
