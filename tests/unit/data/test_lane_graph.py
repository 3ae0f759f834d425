import numpy as np
import pytest
from hypothesis import given, settings

from tests.graphs import inside_graph, random_graph, seeds
from topogpt.data.scene.lane_graph import LaneGraph

X, Y = (-52.0, 52.0), (-32.0, 32.0)


def _line(x0, y0, x1, y1, k=20):
    return np.stack([np.linspace(x0, x1, k), np.linspace(y0, y1, k)], -1)


def _edge_set(g):
    return set(map(tuple, g.edges.tolist()))


# ---------------------------------------------------------------- validation / bad input
def test_nan_lane_is_a_clear_error_naming_the_field():
    lanes = np.stack([_line(0, 0, 10, 0), _line(0, 3, 10, 3)])
    lanes[1, 4, 0] = np.nan
    with pytest.raises(ValueError, match=r"'scene_7'.*'lanes'.*NaN.*\[1\]"):
        LaneGraph(lanes, name="scene_7")


def test_one_point_lanes_error_or_counted_skip():
    with pytest.raises(ValueError, match=r"\(M, K>=2, 2\)"):
        LaneGraph(np.zeros((3, 1, 2)))
    g = LaneGraph.from_polylines([_line(0, 0, 10, 0), np.array([[1.0, 1.0]]), _line(10, 0, 20, 0)], [[0, 2], [1, 2]])
    assert g.num_lanes == 2 and g.skips == {"short_polylines": 1, "edges_to_skipped_lanes": 1}
    assert _edge_set(g) == {(0, 1)}


def test_zero_length_lanes_error_or_counted_skip():
    lanes = np.stack([_line(0, 0, 10, 0), np.full((20, 2), 3.0)])
    with pytest.raises(ValueError, match=r"zero-length lane\(s\) \[1\]"):
        LaneGraph(lanes, name="m")
    g = LaneGraph.from_polylines(list(lanes), [[0, 1]])
    assert g.num_lanes == 1 and g.skips["zero_length_lanes"] == 1 and g.skips["edges_to_skipped_lanes"] == 1


def test_nonfinite_polylines_are_skipped_by_from_polylines():
    bad = _line(0, 0, 5, 5)
    bad[3] = np.inf
    g = LaneGraph.from_polylines([bad, _line(0, 0, 5, 0)])
    assert g.num_lanes == 1 and g.skips == {"nonfinite_polylines": 1}


def test_edges_to_missing_lanes_are_an_error():
    lanes = np.stack([_line(0, 0, 10, 0), _line(10, 0, 20, 0)])
    with pytest.raises(ValueError, match=r"'edges' row\(s\) \[1\] point to missing lanes"):
        LaneGraph(lanes, [[0, 1], [1, 5]])
    with pytest.raises(ValueError, match="missing lanes"):
        LaneGraph(lanes, [[-1, 0]])
    with pytest.raises(ValueError, match=r"\(E, 2\)"):
        LaneGraph(lanes, [0, 1, 1])


def test_self_loops_and_duplicate_edges_are_dropped_and_counted():
    lanes = np.stack([_line(0, 0, 10, 0), _line(10, 0, 20, 0)])
    g = LaneGraph(lanes, [[0, 1], [1, 1], [0, 1], [0, 1]])
    assert g.edges.tolist() == [[0, 1]]
    assert g.skips == {"self_loop_edges": 1, "duplicate_edges": 2}


def test_empty_scene():
    g = LaneGraph.empty()
    assert g.num_lanes == 0 and g.edges.shape == (0, 2)
    assert g.crop(X, Y).num_lanes == 0 and g.sort()[0].num_lanes == 0


def test_per_lane_field_shapes_are_checked():
    lanes = np.stack([_line(0, 0, 10, 0)])
    with pytest.raises(ValueError, match="'ids'"):
        LaneGraph(lanes, ids=[1, 2])
    with pytest.raises(ValueError, match="'z'"):
        LaneGraph(lanes, z=np.zeros((1, 3)))
    with pytest.raises(ValueError, match="'scores' has NaN"):
        LaneGraph(lanes, scores=[np.nan])


# ---------------------------------------------------------------- transforms
@settings(max_examples=40, deadline=None)
@given(seeds)
def test_transform_then_inverse_is_identity(seed):
    g = random_graph(seed)
    rng = np.random.default_rng(seed)
    theta, t = rng.uniform(-np.pi, np.pi), rng.uniform(-30, 30, 2)
    back = g.transform(theta, t).inverse_transform(theta, t)
    assert np.allclose(back.lanes, g.lanes, atol=1e-4)
    assert np.array_equal(back.edges, g.edges)


def test_transform_rotates_counter_clockwise():
    g = LaneGraph(np.stack([_line(0, 0, 10, 0)]))
    r = g.transform(np.pi / 2, (1.0, 2.0))
    assert np.allclose(r.lanes[0, -1], [1.0, 12.0], atol=1e-5)


def test_mirror_flips_y_and_keeps_travel_direction():
    g = random_graph(5)
    m = g.mirror()
    assert np.array_equal(m.lanes[..., 0], g.lanes[..., 0]) and np.array_equal(m.lanes[..., 1], -g.lanes[..., 1])
    assert np.array_equal(m.edges, g.edges)
    # Still connected end -> start: the successor starts where the predecessor ends.
    for a, b in m.edges.tolist():
        assert np.array_equal(m.lanes[a, -1], m.lanes[b, 0])
    assert m.mirror().allclose(g, atol=0)


# ---------------------------------------------------------------- crop
@settings(max_examples=60, deadline=None)
@given(seeds)
def test_crop_never_leaves_a_point_outside(seed):
    g = random_graph(seed, box=(70.0, 50.0), length=(10.0, 60.0))
    c = g.crop(X, Y)
    if c.num_lanes:
        assert (c.lanes[..., 0] >= X[0]).all() and (c.lanes[..., 0] <= X[1]).all()
        assert (c.lanes[..., 1] >= Y[0]).all() and (c.lanes[..., 1] <= Y[1]).all()
    # Every surviving edge still joins an end to a start.
    for a, b in c.edges.tolist():
        assert np.allclose(c.lanes[a, -1], c.lanes[b, 0], atol=1e-5)


def test_crop_cuts_at_the_border_and_splits_reentering_lanes():
    x = np.linspace(-70, 70, 200)
    wave = np.stack([x, 40 * np.sin(x / 15)], -1)  # leaves and re-enters through y = +-32
    straight = _line(-70, 1, 70, 1, 50)
    g = LaneGraph.from_polylines([wave, straight], k=20)
    c = g.crop(X, Y)
    assert c.num_lanes > 2  # the wave became several lanes
    assert np.allclose(sorted(np.abs(c.lanes[c.lanes[:, 0, 1] == 1.0][0, [0, -1], 0])), [52, 52], atol=1e-4)
    on_border = lambda p: np.isclose(np.abs(p[0]), 52, atol=1e-4) or np.isclose(np.abs(p[1]), 32, atol=1e-4)  # noqa: E731
    for lane in c.lanes:
        assert on_border(lane[0]) and on_border(lane[-1])


def test_crop_keeps_edges_only_where_both_endpoints_stay_inside():
    a, b, c_ = _line(-80, 0, -40, 0), _line(-40, 0, 0, 0), _line(0, 0, 60, 0)
    g = LaneGraph(np.stack([a, b, c_]), [[0, 1], [1, 2]])
    c = g.crop(X, Y)
    assert c.num_lanes == 3
    # a is cut at x = -52 (its end survives), c is cut at x = 52 (its start survives): both edges stay.
    assert _edge_set(c) == {(0, 1), (1, 2)}
    g2 = LaneGraph(np.stack([_line(-40, 0, 60, 0), _line(60, 0, 70, 0), _line(-60, 5, -55, 5)]), [[0, 1]])
    c2 = g2.crop(X, Y)
    assert c2.num_lanes == 1 and len(c2.edges) == 0
    assert c2.skips["cropped_edges"] == 1 and c2.skips["cropped_lanes"] == 2


def test_crop_inside_graph_is_unchanged():
    g = inside_graph(11)
    assert g.crop(X, Y).allclose(g, atol=0)


def test_crop_carries_z_ids_and_scores():
    lanes = np.stack([_line(-60, 0, 40, 0)])
    z = np.linspace(0, 10, 20)[None]
    g = LaneGraph(lanes, z=z, ids=[77], scores=[0.5]).crop(X, Y)
    assert g.ids.tolist() == [77] and g.scores.tolist() == [0.5]
    assert np.isclose(g.z[0, 0], 8.0 / 100 * 10, atol=1e-4) and np.isclose(g.z[0, -1], 10.0)


# ---------------------------------------------------------------- sort / resample / subset
@settings(max_examples=40, deadline=None)
@given(seeds)
def test_sort_is_invariant_to_input_order(seed):
    g = inside_graph(seed, n_chains=6)
    perm = np.random.default_rng(seed).permutation(g.num_lanes)
    shuffled = g.subset(perm)
    s1, p1 = g.sort()
    s2, p2 = shuffled.sort()
    assert np.array_equal(s1.lanes, s2.lanes)
    assert _edge_set(s1) == _edge_set(s2)
    assert np.array_equal(g.lanes[p1], s1.lanes)


def test_sort_order_is_lexicographic_on_bucketed_keys():
    lanes = np.stack([_line(10, 0, 20, 0), _line(-5, 3, 5, 3), _line(-5.2, -3, 5, -3), _line(-20, 8, -10, 8)])
    s, perm = LaneGraph(lanes, [[1, 0]]).sort(tol=0.5)
    # xmin -20 first; then the two lanes at xmin -5 / -5.2 fall in different 0.5 m buckets (-11, -10).
    assert perm.tolist() == [3, 2, 1, 0]
    assert _edge_set(s) == {(2, 3)}


def test_sort_on_start_points():
    # a lane running towards -x from x = 20 has xmin -20: first by extent, last by start
    lanes = np.stack([_line(20, 0, -20, 0), _line(-5, 3, 5, 3), _line(-5, -3, 5, -3), _line(-10, 8, 0, 8)])
    assert LaneGraph(lanes).sort(tol=0.5)[1].tolist() == [0, 3, 2, 1]
    assert LaneGraph(lanes).sort(tol=0.5, key="start")[1].tolist() == [3, 2, 1, 0]
    with pytest.raises(ValueError, match="key must be one of"):
        LaneGraph(lanes).sort(key="end")


def test_resample_changes_k_keeps_endpoints():
    g = random_graph(8)
    r = g.resample(11)
    assert r.lanes.shape == (g.num_lanes, 11, 2)
    assert np.array_equal(r.lanes[:, [0, -1]], g.lanes[:, [0, -1]])


def test_subset_remaps_edges():
    g = LaneGraph(np.stack([_line(0, 0, 1, 0), _line(1, 0, 2, 0), _line(2, 0, 3, 0)]), [[0, 1], [1, 2]])
    s = g.subset([2, 1])
    assert _edge_set(s) == {(1, 0)}


def test_dict_round_trip():
    g = random_graph(9)
    assert LaneGraph.from_dict(g.to_dict()).allclose(g, atol=0)


def test_a_crop_that_keeps_no_lane_of_a_graph_with_z_is_an_empty_graph_with_z():
    """No lane inside the box, k != K: the empty graph keeps its (0, k) z (it used to fail in a concatenate)."""
    g = LaneGraph(np.array([[[100, 0], [110, 0], [120, 0]]], np.float32), z=np.zeros((1, 3), np.float32))
    out = g.crop((-52, 52), (-32, 32), k=11)
    assert out.num_lanes == 0 and out.z is not None and out.z.shape == (0, 11)
