import numpy as np
import pytest

from topogpt.data.maps.merge import merge_lanes
from topogpt.data.maps.scenes import (
    RetrievalConfig,
    SceneCutter,
    densify,
    sample_lane_poses,
    subsample_log_poses,
    thin_poses,
    validate_scene,
)
from topogpt.data.maps.sources.base import GlobalMap
from topogpt.data.maps.sources.carla import fetch_carla_maps
from topogpt.data.maps.sources.lanelet2 import read_lanelet2
from topogpt.data.scene.lane_graph import LaneGraph

X, Y = (-52.0, 52.0), (-32.0, 32.0)


def seg(a, b, n=3):
    return np.linspace(a, b, n)


def fork_map() -> GlobalMap:
    lanes = [
        seg([0, 0], [100, 0], 11),
        seg([100, 0], [200, 0], 2),
        seg([100, 0], [200, 40], 5),
        seg([0, 4], [200, 4], 2),
    ]
    return merge_lanes(GlobalMap.build("fork", "test", [1, 2, 3, 4], lanes, [[2, 3], [], [], []]))


def test_densify_keeps_geometry():
    flat = np.array([[0, 0], [10, 0], [10, 0.5], [5, 5], [5, 8]], float)
    offsets = np.array([0, 3, 5])
    out, off = densify(flat, offsets, 1.0)
    assert off.tolist()[0] == 0 and off[-1] == len(out)
    seg_len = np.linalg.norm(np.diff(out, axis=0), axis=1)
    seg_len[off[1:-1] - 1] = 0
    assert seg_len.max() <= 1.0 + 1e-9
    np.testing.assert_array_equal(out[off[:-1]], flat[offsets[:-1]])
    np.testing.assert_array_equal(out[off[1:] - 1], flat[offsets[1:] - 1])
    assert off[1] == 12  # 10 + 1 segments, 12 points


def test_lane_poses_spacing_and_heading():
    g = GlobalMap.build("m", "t", [1], [seg([0, 0], [0, 100], 5)], [[]])
    p = sample_lane_poses(g, 20.0)
    np.testing.assert_allclose(p[:, 1], [10, 30, 50, 70, 90])
    np.testing.assert_allclose(p[:, 2], np.pi / 2)


def test_thin_and_log_subsample():
    poses = np.array([[0, 0, 0], [3, 0, 0], [12, 0, 0], [13, 0, 0], [30, 0, 0]], float)
    assert thin_poses(poses, 10.0).tolist() == [0, 2, 4]
    log_poses = np.stack([np.arange(0, 50, 1.0), np.zeros(50), np.zeros(50)], 1)
    keep = subsample_log_poses(log_poses, ["a"] * 25 + ["b"] * 25, 10.0)
    assert keep.tolist() == [0, 10, 20, 25, 35, 45]


def test_scene_frame_crop_and_edges():
    g = fork_map()
    cut = SceneCutter(g, RetrievalConfig())
    pose = np.array([100.0, 0.0, 0.0])
    s = cut.cut(pose, cut.query(pose[None])[0])
    assert isinstance(s, LaneGraph) and s.num_points == 20
    assert validate_scene(s, X, Y) is None
    # Lane 1 now ends at the ego origin and forks into 2 and 3.
    by_id = {int(i): k for k, i in enumerate(s.ids)}
    np.testing.assert_allclose(s.lanes[by_id[1]][-1], [0, 0], atol=1e-5)
    np.testing.assert_allclose(s.lanes[by_id[1]][0], [-52, 0], atol=1e-4)
    assert {(by_id[1], by_id[2]), (by_id[1], by_id[3])} == set(map(tuple, s.edges.tolist()))
    # Heading pi/2: x forward is map +y, so map +x lanes run to -y in the ego frame.
    s2 = cut.cut(np.array([100.0, 0.0, np.pi / 2]), cut.query(np.array([[100.0, 0.0]]))[0])
    assert s2.lanes[..., 1].min() == pytest.approx(-32, abs=1e-4)
    # ego x = map y - 0: every lane has map y in [0, 12.8] inside the window (lane 3 rises 0.4 m per m)
    assert s2.lanes[..., 0].min() >= -1e-5 and s2.lanes[..., 0].max() <= 12.8 + 1e-4
    assert validate_scene(s2, X, Y) is None


def test_far_pose_is_empty_and_counted():
    cut = SceneCutter(fork_map())
    pose = np.array([1000.0, 1000.0, 0.0])
    assert cut.cut(pose, cut.query(pose[None])[0]) is None
    assert cut.skips["empty_scene"] == 1


def test_lane_cap_drops_farthest():
    lanes = [seg([-50, y], [50, y], 2) for y in np.arange(-30, 31, 2.0)]
    g = merge_lanes(GlobalMap.build("many", "t", list(range(len(lanes))), lanes, [[] for _ in lanes]))
    cut = SceneCutter(g, RetrievalConfig(max_lanes=5))
    s = cut.cut(np.zeros(3), cut.query(np.zeros((1, 3)))[0])
    assert s.num_lanes == 5 and cut.skips["lanes_over_cap"] == len(lanes) - 5
    assert np.abs(s.lanes[..., 1]).max() <= 4 + 1e-5


def test_validate_catches_bad_scenes():
    lanes = np.stack([seg([0, 0], [10, 0], 20), seg([10.1, 0], [20, 0], 20)]).astype(np.float32)
    assert validate_scene(LaneGraph(lanes, [[0, 1]]), X, Y) == "endpoints_not_identical"
    assert validate_scene(LaneGraph(lanes * 10), X, Y) == "outside_range"


def test_carla_town_scenes_all_valid():
    g = merge_lanes(read_lanelet2(fetch_carla_maps() / "carla_Town10HD" / "carla_Town10HD.osm"))
    cut = SceneCutter(g)
    poses = cut.poses()
    scenes = list(cut.scenes(poses))
    assert len(scenes) > 50
    for _, s in scenes:
        assert validate_scene(s, X, Y) is None
        assert s.lanes.dtype == np.float32 and s.num_points == 20
    assert sum(len(s.edges) for _, s in scenes) > len(scenes)  # topology survives the crop
    assert not any(k.startswith("invalid") for k in cut.skips)


def test_boundaries_in_ego_frame_and_clipped():
    lanes = [seg([0, 0], [200, 0], 5)]
    left = [seg([0, 1.75], [200, 1.75], 5)]
    right = [seg([0, -1.75], [200, -1.75], 5)]
    g = merge_lanes(
        GlobalMap.build(
            "b", "t", [7], lanes, [[]], left=left, right=right, left_marks=["solid"], right_marks=["dashed"]
        )
    )
    cut = SceneCutter(g, RetrievalConfig(with_boundaries=True))
    pose = np.array([100.0, 0.0, np.pi])  # facing -x: the map's left bound is on the ego's right
    s = cut.cut(pose, cut.query(pose[None])[0])
    b = cut.boundaries(pose, s.ids)
    assert b["bound_ids"].tolist() == [7]
    lp = b["left_points"]
    np.testing.assert_allclose(lp[:, 1], -1.75, atol=1e-5)
    np.testing.assert_allclose([lp[:, 0].min(), lp[:, 0].max()], [-52, 52], atol=1e-4)
    assert b["left_marks"] == "solid" and b["right_marks"] == "dashed"
    assert b["left_offsets"].tolist() == [0, len(lp)] and b["left_part"].tolist() == [0]
