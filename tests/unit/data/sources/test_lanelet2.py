import json

import numpy as np
import pytest
from map_fixtures import chain_map, straight, write_lanelet2_osm

from topogpt.data.merge import endpoint_gaps
from topogpt.data.sources.carla import TOWNS, fetch_carla_maps
from topogpt.data.sources.lanelet2 import read_lanelet2


@pytest.fixture(scope="module")
def carla_dir():
    return fetch_carla_maps()


@pytest.mark.parametrize("left_handed", [False, True])
@pytest.mark.parametrize("centerline", [True, False])
def test_fixture_map_read(tmp_path, left_handed, centerline):
    path = write_lanelet2_osm(tmp_path / "m.osm", chain_map(), left_handed=left_handed, centerline=centerline)
    m = read_lanelet2(path)
    assert m.ids.tolist() == [1, 2, 3, 4]
    assert sorted(map(tuple, m.edges.tolist())) == [(0, 1), (1, 2), (1, 3)]
    # Travel direction kept (+x) and the map is right-handed: the left bound lies at +y of lane A.
    np.testing.assert_allclose(m.lanes[0][[0, -1]], [[0, 0], [10, 0]], atol=1e-3)
    np.testing.assert_allclose(m.left[0][0], [0, 1.75], atol=1e-3)
    np.testing.assert_allclose(m.right[0][0], [0, -1.75], atol=1e-3)
    assert m.left_marks[0] == "line_thin_solid" and m.right_marks[0] == "line_thin_dashed"
    assert endpoint_gaps(m).max() < 1e-3


def test_missing_file_and_bad_xml(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.osm"):
        read_lanelet2(tmp_path / "nope.osm")
    bad = tmp_path / "bad.osm"
    bad.write_text("<osm><node id=")
    with pytest.raises(ValueError, match="bad.osm"):
        read_lanelet2(bad)


def test_bad_metadata_names_file(tmp_path):
    path = write_lanelet2_osm(tmp_path / "m.osm", chain_map())
    (tmp_path / "metadata.json").write_text("{not json")
    with pytest.raises(ValueError, match="metadata.json"):
        read_lanelet2(path)


def test_degenerate_lanelet_is_skipped_and_bridged(tmp_path):
    lls = chain_map()
    # A zero-length lanelet between A and B: dropped, counted, and A still reaches B.
    z = {"id": 9, "left": np.array([[10, 1.75], [10, 1.75]]), "right": np.array([[10, -1.75], [10, -1.75]])}
    lls = [lls[0], z, {"id": 2, **straight(10, 20, 0)}, *lls[2:]]
    m = read_lanelet2(write_lanelet2_osm(tmp_path / "m.osm", lls))
    assert 9 not in m.ids.tolist()
    assert m.skips["zero_length_lanes"] == 1
    idx = {int(i): k for k, i in enumerate(m.ids)}
    assert (idx[1], idx[2]) in set(map(tuple, m.edges.tolist()))


def test_carla_towns_read(carla_dir):
    for town in TOWNS:
        path = carla_dir / f"carla_{town}" / f"carla_{town}.osm"
        assert json.loads(path.with_name("metadata.json").read_text())["left_handed_coordinates"]
        m = read_lanelet2(path)
        assert m.num_lanes > 50 and len(m.edges) > m.num_lanes // 2
        assert len(np.unique(m.edges, axis=0)) == len(m.edges)  # de-duplicated (Town07 repeats some)
        assert endpoint_gaps(m).max() < 0.5  # every successor starts where its predecessor ends
        # Right-handed after the mirror: the left bound is left of the travel direction.
        h = np.stack([c[1] - c[0] for c in m.lanes])
        d = np.stack([lb[0] - c[0] for lb, c in zip(m.left, m.lanes, strict=False)])
        e = np.stack([rb[0] - c[0] for rb, c in zip(m.right, m.lanes, strict=False)])
        # (a few lanes start with zero width, where bounds and centerline meet)
        assert (h[:, 0] * d[:, 1] - h[:, 1] * d[:, 0] > 0).mean() > 0.98
        assert (h[:, 0] * e[:, 1] - h[:, 1] * e[:, 0] < 0).mean() > 0.98


def test_carla_right_hand_traffic(carla_dir):
    """CARLA drives on the right: after the mirror, the oncoming lane of a straight two-way road is on the left."""
    m = read_lanelet2(carla_dir / "carla_Town01" / "carla_Town01.osm")
    mid = np.stack([c[len(c) // 2] for c in m.lanes])
    head = np.stack([c[min(len(c) // 2 + 1, len(c) - 1)] - c[len(c) // 2 - 1] for c in m.lanes])
    head /= np.linalg.norm(head, axis=1, keepdims=True)
    votes = []
    for i in range(m.num_lanes):
        d = mid - mid[i]
        dist = np.linalg.norm(d, axis=1)
        opp = (head @ head[i] < -0.9) & (dist > 2) & (dist < 6)
        if opp.any():
            j = np.flatnonzero(opp)[np.argmin(dist[opp])]
            votes.append(head[i, 0] * d[j, 1] - head[i, 1] * d[j, 0] > 0)
    assert len(votes) > 20 and np.mean(votes) > 0.9


def test_ring_road_osm_merges_to_one_ring_lane(tmp_path):
    """Four lanelets closing a loop (outer bound 60 m square): one ring lane after merging, scenes valid."""
    from topogpt.data.merge import merge_lanes, non_branching_joints
    from topogpt.data.scenes import SceneCutter, validate_scene

    c = np.array([[0, 0], [60, 0], [60, 60], [0, 60]], float)  # centerline corners, counter-clockwise
    lls = []
    for k in range(4):
        a, b = c[k], c[(k + 1) % 4]
        d = (b - a) / np.linalg.norm(b - a)
        n = np.array([-d[1], d[0]]) * 1.75  # left normal
        line = np.linspace(a, b, 7)
        lls.append({"id": 20 + k, "left": line + n, "right": line - n, "center": line})
    # Corners: the bounds of consecutive lanelets must share nodes, so cut them at the corner diagonals.
    for k in range(4):
        nxt = lls[(k + 1) % 4]
        lls[k]["left"][-1] = nxt["left"][0] = (
            lls[k]["center"][-1] + (lls[k]["left"][-1] - lls[k]["center"][-1]) + (nxt["left"][0] - nxt["center"][0])
        )
        lls[k]["right"][-1] = nxt["right"][0] = (
            lls[k]["center"][-1] + (lls[k]["right"][-1] - lls[k]["center"][-1]) + (nxt["right"][0] - nxt["center"][0])
        )
    m = read_lanelet2(write_lanelet2_osm(tmp_path / "ring.osm", lls))
    assert len(m.edges) == 4
    g = merge_lanes(m)
    assert g.num_lanes == 1 and g.rings.tolist() == [True] and g.ids.tolist() == [20]
    assert len(non_branching_joints(g)) == 0
    np.testing.assert_array_equal(g.lanes[0][0], g.lanes[0][-1])
    cut = SceneCutter(g)
    scenes = list(cut.scenes(cut.poses()))
    assert scenes and all(validate_scene(s, (-52, 52), (-32, 32)) is None for _, s in scenes)
