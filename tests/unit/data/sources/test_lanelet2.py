import json
import logging
import math
import re

import numpy as np
import pytest
from map_fixtures import ORDINARY_ORIGIN, chain_map, ordinary_map, straight, write_lanelet2_osm

from topogpt.data.maps.merge import endpoint_gaps
from topogpt.data.maps.sources import read_map
from topogpt.data.maps.sources.carla import TOWNS, fetch_carla_maps
from topogpt.data.maps.sources.lanelet2 import INVERTED_ID_OFFSET, read_lanelet2

#: Counts of the CARLA towns read before the reader took lanelet2's semantics (commit a2ad2dc):
#: lanes, edges, forks, merges of the GlobalMap, then lanes, edges, forks, merges after merge_lanes.
CARLA_COUNTS = {
    "Town01": (124, 160, 36, 36, 108, 144, 36, 36),
    "Town02": (88, 112, 24, 24, 72, 96, 24, 24),
    "Town03": (417, 503, 68, 72, 226, 312, 68, 72),
    "Town04": (463, 559, 56, 60, 215, 311, 56, 60),
    "Town06": (466, 487, 15, 25, 68, 89, 15, 25),
    "Town07": (279, 357, 67, 67, 213, 291, 67, 67),
    "Town10HD": (168, 200, 27, 30, 89, 121, 27, 30),
}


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
    from topogpt.data.maps.merge import merge_lanes, non_branching_joints
    from topogpt.data.maps.scenes import SceneCutter, validate_scene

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


@pytest.mark.parametrize("town", TOWNS)
def test_carla_counts_unchanged(carla_dir, town):
    from topogpt.data.maps.merge import merge_lanes

    m = read_lanelet2(carla_dir / f"carla_{town}" / f"carla_{town}.osm")
    g = merge_lanes(m)
    assert (m.num_lanes, len(m.edges), *m.count_forks_merges(), g.num_lanes, len(g.edges), *g.count_forks_merges()) == (
        CARLA_COUNTS[town]
    )
    assert not any(k.startswith("not_passable") for k in m.skips)
    assert (m.ids > 0).all()  # CARLA lanelets are one way: no inverted lanes


# ------------------------------------------------------------------ ordinary (right-handed, georeferenced) maps
def _ordinary(tmp_path, centerline=True, **kw):
    kw.setdefault("metadata", {"lanelet_map_origin": list(ORDINARY_ORIGIN)})
    return write_lanelet2_osm(
        tmp_path / "ordinary.osm", ordinary_map(), origin=ORDINARY_ORIGIN, share_ways=True, centerline=centerline, **kw
    )


def _members(path) -> dict[int, dict[str, int]]:
    """Lanelet id -> {role: way id} of an OSM file."""
    out = {}
    for rid, body in re.findall(r'<relation id="(-?\d+)"[^>]*>(.*?)</relation>', path.read_text(), re.S):
        out[int(rid)] = {role: int(ref) for ref, role in re.findall(r'ref="(-?\d+)" role="(\w+)"', body)}
    return out


def _lanelet2_graph(path, participant="vehicle"):
    import lanelet2
    from lanelet2.io import Origin
    from lanelet2.projection import UtmProjector

    lmap = lanelet2.io.load(str(path), UtmProjector(Origin(*ORDINARY_ORIGIN)))
    rules = lanelet2.traffic_rules.create("de", participant)
    return lmap, rules, lanelet2.routing.RoutingGraph(lmap, rules)


def _xy(ls) -> np.ndarray:
    return np.array([(p.x, p.y) for p in ls])


def test_ordinary_fixture_has_the_features_of_real_maps(tmp_path):
    """The fixture itself: shared bound ways stored against one of their lanelets, an inverted bound."""
    mem = _members(_ordinary(tmp_path))
    assert mem[10]["left"] == mem[11]["left"]  # one way for the middle line, stored along 10 (against 11)
    assert mem[12]["left"] == mem[14]["left"]  # stored along 14 (against 12)
    assert mem[41]["left"] == mem[10]["right"]  # the bicycle lane shares 10's right bound
    lmap, rules, graph = _lanelet2_graph(tmp_path / "ordinary.osm")
    assert lmap.laneletLayer.get(11).leftBound.inverted() and lmap.laneletLayer.get(12).leftBound.inverted()
    assert lmap.laneletLayer.get(12).rightBound.inverted()
    assert not lmap.laneletLayer.get(10).leftBound.inverted()


@pytest.mark.parametrize("centerline", [True, False])
def test_ordinary_map_follows_lanelet2(tmp_path, centerline):
    """Every lanelet2 routing link is an edge joining an end to a start; no lane runs against its lanelet."""
    path = _ordinary(tmp_path, centerline)
    m = read_lanelet2(path)
    lmap, rules, graph = _lanelet2_graph(path)
    idx = {int(i): k for k, i in enumerate(m.ids)}
    edges = {(int(m.ids[a]), int(m.ids[b])) for a, b in m.edges}

    def lid(ll):
        return -ll.id if ll.inverted() else ll.id

    links = set()
    for ll in lmap.laneletLayer:
        for v in (ll, ll.invert()):
            if not rules.canPass(v):
                assert lid(v) not in idx
                continue
            lane = m.lanes[idx[lid(v)]]
            c = _xy(v.centerline)
            np.testing.assert_allclose(lane[[0, -1]], c[[0, -1]], atol=1e-6)  # runs with lanelet2's centerline
            np.testing.assert_allclose(m.left[idx[lid(v)]], _xy(v.leftBound), atol=1e-6)
            np.testing.assert_allclose(m.right[idx[lid(v)]], _xy(v.rightBound), atol=1e-6)
            for f in graph.following(v, False):
                links.add((lid(v), lid(f)))
                assert np.linalg.norm(lane[-1] - m.lanes[idx[lid(f)]][0]) < 0.03
    assert edges == links == {(10, 12), (10, 13), (14, 11), (21, 20), (20, 10), (-20, -21)}
    # Travel directions of the fixture (right-handed, metres from the origin).
    heads = {int(i): lane[-1] - lane[0] for i, lane in zip(m.ids, m.lanes, strict=True)}
    assert heads[10][0] > 0 and heads[11][0] < 0 and heads[12][0] > 0 and heads[14][0] < 0
    np.testing.assert_allclose(m.lanes[idx[10]][0], [0, -1.75], atol=1e-6)
    # The left bound is left of the travel direction on every lane.
    for lane, lb in zip(m.lanes, m.left, strict=True):
        h, d = lane[-1] - lane[0], lb[len(lb) // 2] - lane[len(lane) // 2]
        assert h[0] * d[1] - h[1] * d[0] > 0
    assert m.left_marks[idx[10]] == "line_thin_solid"


def test_two_way_lanelet_gives_two_lanes(tmp_path):
    m = read_lanelet2(_ordinary(tmp_path))
    idx = {int(i): k for k, i in enumerate(m.ids)}
    assert {20, -20, 21, -21} <= set(idx)
    a, b = m.lanes[idx[20]], m.lanes[idx[-20]]
    np.testing.assert_allclose(a, b[::-1], atol=1e-6)
    np.testing.assert_allclose(m.left[idx[-20]], m.right[idx[20]][::-1], atol=1e-6)
    assert sorted(idx) == [-21, -20, 10, 11, 12, 13, 14, 20, 21]


def test_non_vehicle_lanelets_skipped_and_counted(tmp_path, caplog):
    path = _ordinary(tmp_path)
    with caplog.at_level(logging.INFO, logger="topogpt.data.maps.sources.lanelet2"):
        m = read_lanelet2(path)
    assert not {40, 41, 42, -40, -41, -42} & set(m.ids.tolist())
    assert m.skips["not_passable_vehicle"] == 3
    assert "bicycle_lane 1, crosswalk 1, walkway 1" in caplog.text
    # Another participant: bicycles may use the road and the bicycle lane, not the crosswalk / walkway.
    b = read_map("lanelet2", path, participant="bicycle")[0]
    assert 41 in b.ids.tolist() and b.skips["not_passable_bicycle"] == 2
    p = read_lanelet2(path, participant="pedestrian")
    assert sorted(p.ids.tolist()) == [-42, -40, 40, 42]  # both ways: no one_way tag, pedestrians walk both
    with pytest.raises(ValueError, match="participant 'horse'"):
        read_lanelet2(path, participant="horse")


def test_inverted_ids_with_non_positive_lanelet_ids(tmp_path):
    lls = [{"id": -5, **straight(0, 10, 0), "one_way": "no"}, {"id": 7, **straight(10, 20, 0)}]
    m = read_lanelet2(write_lanelet2_osm(tmp_path / "neg.osm", lls))
    assert sorted(m.ids.tolist()) == [-5, 7, -5 + INVERTED_ID_OFFSET]
    idx = {int(i): k for k, i in enumerate(m.ids)}
    assert {(idx[-5], idx[7])} == set(map(tuple, m.edges.tolist()))


# ------------------------------------------------------------------ origin
def test_origin_from_metadata_and_argument(tmp_path, caplog):
    path = _ordinary(tmp_path)
    with caplog.at_level(logging.WARNING):
        m = read_lanelet2(path)
    assert not caplog.records
    np.testing.assert_allclose(m.lanes[0][0], [0, -1.75], atol=1e-6)
    # metadata `origin` works too; the argument wins over metadata.
    _ordinary(tmp_path, metadata={"origin": {"lat": 49.0, "lon": 8.4}})
    np.testing.assert_allclose(read_lanelet2(path).lanes[0][0], [0, -1.75], atol=1e-6)
    _ordinary(tmp_path, metadata={"lanelet_map_origin": [49.0001, 8.4]})
    assert abs(read_lanelet2(path).lanes[0][0][1] - (-1.75 - 11.12)) < 0.02  # origin 1e-4 deg (11.12 m) north
    np.testing.assert_allclose(read_lanelet2(path, origin=ORDINARY_ORIGIN).lanes[0][0], [0, -1.75], atol=1e-6)


def test_no_origin_far_from_map_warns_with_distortion(tmp_path, caplog):
    path = _ordinary(tmp_path, metadata=False)
    with caplog.at_level(logging.WARNING, logger="topogpt.data.maps.sources.lanelet2"):
        read_lanelet2(path)
    assert "no projection origin given" in caplog.text
    msg = next(r.getMessage() for r in caplog.records if "from the projection origin" in r.getMessage())
    got = re.search(r"off by (-?[\d.]+) % and north is rotated by (-?[\d.]+) deg", msg)
    scale, rot = float(got.group(1)), float(got.group(2))
    # UTM zone 31 of origin (0, 0): central meridian 3 deg E, the map at lon 8.4, lat 49: meridian
    # convergence atan(tan(5.4 deg) sin(49 deg)); scale 0.9996 (1 + (E - 500 km)^2 / (2 R^2)) - 1.
    conv = math.degrees(math.atan(math.tan(math.radians(5.4)) * math.sin(math.radians(49.0))))
    assert abs(abs(rot) - conv) < 0.05
    x = 6371.0 * math.radians(5.4) * math.cos(math.radians(49.0))  # km east of the central meridian
    assert abs(scale - 100 * (0.9996 * (1 + x**2 / (2 * 6371.0**2)) - 1)) < 0.005
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="topogpt.data.maps.sources.lanelet2"):
        read_lanelet2(path, origin=(49.2, 8.4))  # 22 km: fine
    assert not caplog.records


def test_unprojectable_origin_and_bad_origin_values(tmp_path):
    path = _ordinary(tmp_path)
    with pytest.raises(ValueError, match=r"ordinary.osm: nodes at .* cannot be projected"):
        read_lanelet2(path, origin=(0.0, -100.0))
    with pytest.raises(ValueError, match="origin"):
        read_lanelet2(path, origin=(95.0, 0.0))
    _ordinary(tmp_path, metadata={"lanelet_map_origin": ["x", 8.4]})
    with pytest.raises(ValueError, match="metadata.json: field 'lanelet_map_origin'"):
        read_lanelet2(path)


# ------------------------------------------------------------------ references checked before lanelet2 loads
def _corrupt(path, old, new):
    text = path.read_text()
    assert text.count(old) >= 1, old
    path.write_text(text.replace(old, new, 1))
    return path


def _member(path, lanelet, role):
    return _members(path)[lanelet][role]


@pytest.mark.parametrize("role", ["left", "right", "centerline"])
def test_missing_bound_way_is_a_clear_error(tmp_path, role):
    path = _ordinary(tmp_path)
    w = _member(path, 13, role)
    _corrupt(path, f'ref="{w}" role="{role}"', f'ref="999999" role="{role}"')
    with pytest.raises(ValueError, match=rf"ordinary.osm: lanelet 13: member '{role}' points at missing way 999999"):
        read_lanelet2(path)


def test_missing_node_is_a_clear_error(tmp_path):
    path = _ordinary(tmp_path)
    w = _member(path, 13, "left")
    text = path.read_text()
    body = re.search(rf'<way id="{w}"[^>]*>(.*?)</way>', text).group(1)
    n = re.search(r'<nd ref="(\d+)"/>', body).group(1)
    path.write_text(text.replace(body, body.replace(f'<nd ref="{n}"/>', '<nd ref="888888"/>', 1)))
    msg = rf"ordinary.osm: way {w} \(a bound of lanelet 13\) points at missing node 888888"
    with pytest.raises(ValueError, match=msg):
        read_lanelet2(path)


def test_missing_member_and_regulatory_element(tmp_path):
    path = _ordinary(tmp_path)
    w = _member(path, 13, "right")
    _corrupt(path, f'<member type="way" ref="{w}" role="right"/>', "")
    with pytest.raises(ValueError, match="ordinary.osm: lanelet 13 has 0 'right' members, expected exactly one"):
        read_lanelet2(path)
    path = _ordinary(tmp_path)
    _corrupt(path, 'role="left"/>', 'role="left"/><member type="relation" ref="777777" role="regulatory_element"/>')
    with pytest.raises(ValueError, match="lanelet 10: member 'regulatory_element' points at missing relation 777777"):
        read_lanelet2(path)


@pytest.mark.parametrize(("value", "what"), [("abc", "is not a number"), ("123.0", "outside"), ("nan", "outside")])
def test_bad_lat_is_a_clear_error(tmp_path, value, what):
    path = _ordinary(tmp_path)
    node = re.search(r'<node id="(\d+)"[^>]*lat="([^"]+)"', path.read_text())
    _corrupt(path, f'lat="{node.group(2)}"', f'lat="{value}"')
    with pytest.raises(ValueError, match=rf"ordinary.osm: node {node.group(1)}: field 'lat'.*{what}"):
        read_lanelet2(path)


def test_broken_references_never_reach_lanelet2(tmp_path):
    """A map lanelet2 would segfault on (its RoutingGraph): the check raises first, in a fresh process."""
    import subprocess
    import sys

    path = _ordinary(tmp_path)
    _corrupt(path, f'ref="{_member(path, 12, "left")}" role="left"', 'ref="999999" role="left"')
    code = f"from topogpt.data.maps.sources.lanelet2 import read_lanelet2\nread_lanelet2({str(path)!r})"
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 1 and "ValueError" in res.stderr and "missing way 999999" in res.stderr


@pytest.mark.parametrize("origin", [(0.0, 0.0), ORDINARY_ORIGIN])
def test_left_handed_map_is_mirrored_before_lanelet2_reads_it(tmp_path, origin):
    """A left-handed map (metadata.json `left_handed_coordinates`) reads as its right-handed twin, at any origin."""
    meta = {"lanelet_map_origin": list(origin)}
    kw = {"origin": origin, "share_ways": True, "metadata": meta}
    right = read_lanelet2(write_lanelet2_osm(tmp_path / "r" / "m.osm", ordinary_map(), **kw))
    left = read_lanelet2(write_lanelet2_osm(tmp_path / "l" / "m.osm", ordinary_map(), left_handed=True, **kw))
    assert left.ids.tolist() == right.ids.tolist() and left.edges.tolist() == right.edges.tolist()
    for a, b in zip(left.lanes + left.left + left.right, right.lanes + right.left + right.right, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-5)  # the fixture writes lat/lon to 1e-11 deg (1 um)
