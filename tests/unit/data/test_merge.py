import numpy as np
import pytest

from topogpt.data.maps.merge import endpoint_gaps, merge_graph, merge_lanes, non_branching_joints
from topogpt.data.maps.sources.base import GlobalMap
from topogpt.data.maps.sources.carla import TOWNS, fetch_carla_maps
from topogpt.data.maps.sources.lanelet2 import read_lanelet2
from topogpt.data.scene.lane_graph import LaneGraph


def seg(a, b, n=3):
    return np.linspace(a, b, n)


def make(lanes: dict[int, np.ndarray], succ: dict[int, list[int]], **kw) -> GlobalMap:
    ids = list(lanes)
    return GlobalMap.build("t", "test", ids, [lanes[i] for i in ids], succ, **kw)


def edges_by_id(g):
    return {(int(g.ids[u]), int(g.ids[v])) for u, v in g.edges}


def test_chain_merges_until_fork():
    # 1 -> 2 -> 3 -> {4, 5}; 4 -> 6. Expect 123 | 46 | 5
    lanes = {
        1: seg([0, 0], [10, 0]),
        2: seg([10, 0], [20, 0]),
        3: seg([20, 0], [30, 0]),
        4: seg([30, 0], [40, 0]),
        5: seg([30, 0], [40, 5]),
        6: seg([40, 0], [50, 0]),
    }
    g = merge_lanes(make(lanes, {1: [2], 2: [3], 3: [4, 5], 4: [6]}))
    assert sorted(g.ids.tolist()) == [1, 4, 5]
    assert edges_by_id(g) == {(1, 4), (1, 5)}
    i1 = g.ids.tolist().index(1)
    np.testing.assert_allclose(g.lanes[i1][[0, -1]], [[0, 0], [30, 0]])
    assert len(g.lanes[i1]) == 7  # joints not duplicated
    assert len(non_branching_joints(g)) == 0
    assert g.count_forks_merges() == (1, 0)


def test_merge_joint_splits_too():
    # {1, 2} -> 3 -> 4: 3 has two predecessors, so 3-4 merges but 1/2 stay.
    lanes = {1: seg([0, 0], [10, 0]), 2: seg([0, 5], [10, 0]), 3: seg([10, 0], [20, 0]), 4: seg([20, 0], [30, 0])}
    g = merge_lanes(make(lanes, {1: [3], 2: [3], 3: [4]}))
    assert sorted(g.ids.tolist()) == [1, 2, 3]
    assert edges_by_id(g) == {(1, 3), (2, 3)}
    assert g.count_forks_merges() == (0, 1)


def test_ring_becomes_one_lane_cut_at_smallest_id():
    sq = np.array([[0, 0], [10, 0], [10, 10], [0, 10]], float)
    lanes = {7: seg(sq[0], sq[1]), 5: seg(sq[1], sq[2]), 9: seg(sq[2], sq[3]), 6: seg(sq[3], sq[0])}
    g = merge_lanes(make(lanes, {7: [5], 5: [9], 9: [6], 6: [7]}))
    assert g.num_lanes == 1 and g.rings.tolist() == [True]
    assert g.ids.tolist() == [5]
    np.testing.assert_allclose(g.lanes[0][0], [10, 0])
    np.testing.assert_allclose(g.lanes[0][-1], [10, 0])
    assert g.lengths()[0] == pytest.approx(40.0)
    assert g.edges.tolist() == [[0, 0]]  # the closing joint is kept as a self-loop


def test_duplicates_removed_and_edges_moved():
    lanes = {1: seg([0, 0], [10, 0]), 2: seg([0, 0], [10, 0]), 3: seg([10, 0], [20, 0]), 4: seg([10, 0], [20, 9])}
    g = merge_lanes(make(lanes, {2: [3, 4]}))
    assert g.skips["duplicate_lanes"] == 1
    assert sorted(g.ids.tolist()) == [1, 3, 4]
    assert edges_by_id(g) == {(1, 3), (1, 4)}


def test_snap_makes_connected_endpoints_identical():
    lanes = {1: seg([0, 0], [10, 0]), 2: seg([10.2, 0.1], [20, 0]), 3: seg([10.1, -0.1], [20, -5])}
    g = merge_lanes(make(lanes, {1: [2, 3]}))
    assert endpoint_gaps(g).max() == 0.0
    e = g.edges
    assert all(np.array_equal(g.lanes[u][-1], g.lanes[v][0]) for u, v in e)


def test_boundaries_follow_the_merge():
    lanes = {1: seg([0, 0], [10, 0]), 2: seg([10, 0], [20, 0])}
    left = [seg([0, 2], [10, 2]), seg([10, 2], [20, 2])]
    right = [seg([0, -2], [10, -2]), seg([10, -2], [20, -2])]
    g = merge_lanes(
        make(lanes, {1: [2]}, left=left, right=right, left_marks=["solid", "dashed"], right_marks=["a", "b"])
    )
    assert g.num_lanes == 1
    np.testing.assert_allclose(g.left[0][[0, -1]], [[0, 2], [20, 2]])
    assert g.left_marks == ["solid"]


def test_bad_items_counted():
    lanes = {1: seg([0, 0], [10, 0]), 2: np.array([[1.0, np.nan], [2, 2]]), 3: np.array([[5.0, 5.0]])}
    g = make(lanes, {1: [2, 3, 99]})
    assert g.skips == {
        "nonfinite_polylines": 1,
        "short_polylines": 1,
        "bridged_dropped_lanes": 2,
        "dangling_successors": 1,
    }
    assert g.ids.tolist() == [1]


def test_repeated_id_raises():
    with pytest.raises(ValueError, match="lane id 1"):
        GlobalMap.build("t", "test", [1, 1], [seg([0, 0], [1, 0])] * 2, [[], []], where="f.json")


@pytest.mark.parametrize("town", TOWNS)
def test_carla_towns_merge(town):
    g0 = read_lanelet2(fetch_carla_maps() / f"carla_{town}" / f"carla_{town}.osm")
    g = merge_lanes(g0)
    assert g.num_lanes < g0.num_lanes
    assert len(non_branching_joints(g)) == 0  # only forks / merges (rings are self-loops, excluded)
    assert endpoint_gaps(g).max() == 0.0
    assert g.lengths().sum() == pytest.approx(g0.lengths().sum(), rel=1e-6)
    # Merging never changes the forks and merges.
    assert g.count_forks_merges() == g0.count_forks_merges()


def test_merge_graph_joins_a_scene_where_a_removed_branch_left_a_one_to_one_joint():
    """A fork a -> {b, c}, then b -> d: without c the chain a, b, d is one lane; nothing else changes."""
    a, b, c, d = seg((0, 0), (10, 0)), seg((10, 0), (20, 0)), seg((10, 0), (20, 5)), seg((20, 0), (30, 0))
    e = (5, 5)
    g = LaneGraph.from_polylines([a, b, c, d, seg((0, 5), e)], [(0, 1), (0, 2), (1, 3)], k=11)
    assert merge_graph(g).num_lanes == 4  # a | b + d | c | the lone lane: only b -> d does not branch
    sub = merge_graph(g.subset(np.array([True, True, False, True, True])))
    assert sub.num_lanes == 2 and len(sub.edges) == 0 and sub.skips["merged_joints"] == 2
    joined = sub.lanes[np.argmax(np.ptp(sub.lanes[..., 0], axis=1))]
    assert np.allclose(joined[[0, -1]], [(0, 0), (30, 0)]) and np.allclose(joined[:, 1], 0)
    assert np.allclose(np.diff(joined[:, 0]), 3.0)  # resampled to 11 points along the whole 30 m
    assert merge_graph(LaneGraph.empty(k=11)).num_lanes == 0
    # an exact repeat (where a crop cuts a fork) is kept once, counted, and the rest still merges
    dup = merge_graph(LaneGraph.from_polylines([a, a, b], [(0, 2), (1, 2)], k=11))
    assert dup.num_lanes == 1 and dup.skips == {"duplicate_lanes": 1, "merged_joints": 1}
