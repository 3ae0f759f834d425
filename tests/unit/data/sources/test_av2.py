import json
import logging

import numpy as np
import pyarrow as pa
import pytest

from tests.unit.data.sources.av2_fixtures import (
    EGO_WAYPOINTS,
    default_tracks,
    drive,
    fixture_segments,
    pts,
    scenario_columns,
    segment,
    write_av2,
    write_av2_scenario,
    write_scenario_parquet,
)
from topogpt.data.maps.merge import merge_lanes, non_branching_joints
from topogpt.data.maps.sources.av2 import POSE_COLUMNS, midline, read_av2, read_ego_poses, scenario_path

__all__ = ["fixture_segments", "pts", "segment", "write_av2"]  # re-exported for older imports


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
    assert m.poses is None and m.pose_logs is None  # no scenario parquet beside it: the map-only fallback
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


# ---------------------------------------------------------------------------------------------- malformed maps
def _set(k, field, value):
    """Mutation: segment k (index in fixture_segments: 0 -> id 10, 1 -> 11, 2 -> 12, 3 -> 13) gets field = value."""

    def f(segs):
        segs[k][field] = value

    return f


def _drop(k, field):
    def f(segs):
        del segs[k][field]

    return f


def _point(k, side, i, c, value):
    """Mutation: point i of the side boundary of segment k gets coordinate c = value (or loses it: ...)."""

    def f(segs):
        p = segs[k][f"{side}_lane_boundary"][i]
        if value is ...:
            del p[c]
        else:
            p[c] = value

    return f


# (mutation, lane segment as named in the message, field as named in the message)
BAD_SEGMENTS = {
    "id str": (_set(1, "id", "x1"), "11", r"\.id: must be an integer lane id, got str 'x1'"),
    "id float": (_set(1, "id", 11.5), "11", r"\.id: must be an integer lane id, got float"),
    "id null": (_set(1, "id", None), "11", r"\.id: must be an integer lane id, got null"),
    "id bool": (_set(1, "id", True), "11", r"\.id: must be an integer lane id, got bool"),
    "id list": (_set(1, "id", [11]), "11", r"\.id: must be an integer lane id, got list"),
    "id too big": (_set(1, "id", 1 << 70), "11", r"\.id: lane id \d+ does not fit in int64"),
    "id missing": (_drop(1, "id"), "11", r": missing field 'id'"),
    "successor str": (_set(0, "successors", [11, "abc"]), "10", r"\.successors\[1\]: must be an integer lane id"),
    "successor float": (_set(0, "successors", [11.0]), "10", r"\.successors\[0\]: must be an integer lane id"),
    "successor null": (_set(0, "successors", [None]), "10", r"\.successors\[0\]: must be an integer lane id"),
    "successors str": (_set(0, "successors", "11"), "10", r"\.successors: must be a list of lane ids, got str"),
    "successors obj": (_set(0, "successors", {"11": 1}), "10", r"\.successors: must be a list of lane ids"),
    "successors missing": (_drop(0, "successors"), "10", r": missing field 'successors'"),
    "predecessor str": (_set(1, "predecessors", ["abc"]), "11", r"\.predecessors\[0\]: must be an integer lane id"),
    "predecessors int": (_set(1, "predecessors", 10), "11", r"\.predecessors: must be a list of lane ids, got int"),
    "left null": (_set(1, "left_lane_boundary", None), "11", r"\.left_lane_boundary: must be a list of \{x, y, z\}"),
    "left str": (_set(1, "left_lane_boundary", "0,1"), "11", r"\.left_lane_boundary: must be a list .*got str"),
    "left obj": (_set(1, "left_lane_boundary", {"x": 1}), "11", r"\.left_lane_boundary: must be a list .*got dict"),
    "left pairs": (
        _set(1, "left_lane_boundary", [[10, 1.8], [20, 1.8]]),
        "11",
        r"\.left_lane_boundary\[0\]: a point must be an \{x, y, z\} object, got list",
    ),
    "right no y": (_point(1, "right", 1, "y", ...), "11", r"\.right_lane_boundary\[1\]: missing field 'y'"),
    "right x str": (_point(1, "right", 0, "x", "abc"), "11", r"\.right_lane_boundary\[0\]\.x: must be a number"),
    "right x num str": (_point(1, "right", 0, "x", "10.0"), "11", r"\.right_lane_boundary\[0\]\.x: must be a number"),
    "left y null": (_point(2, "left", 2, "y", None), "12", r"\.left_lane_boundary\[2\]\.y: must be a number, got null"),
    "left y bool": (_point(2, "left", 0, "y", False), "12", r"\.left_lane_boundary\[0\]\.y: must be a number"),
    "left missing": (_drop(1, "left_lane_boundary"), "11", r": missing field 'left_lane_boundary'"),
    "left mark int": (_set(1, "left_lane_mark_type", 3), "11", r"\.left_lane_mark_type: must be str or null, got int"),
    "right mark list": (_set(1, "right_lane_mark_type", ["A"]), "11", r"\.right_lane_mark_type: must be str or null"),
    "intersection str": (_set(2, "is_intersection", "yes"), "12", r"\.is_intersection: must be bool or null, got str"),
    "intersection int": (_set(2, "is_intersection", 1), "12", r"\.is_intersection: must be bool or null, got int"),
    "lane type int": (_set(1, "lane_type", 1), "11", r"\.lane_type: must be str or null, got int"),
}


@pytest.mark.parametrize("case", list(BAD_SEGMENTS))
def test_malformed_segment_names_file_lane_and_field(tmp_path, case):
    mutate, lane, field = BAD_SEGMENTS[case]
    segs = fixture_segments()
    keys = [str(s["id"]) for s in segs]  # keyed by the ids before the change, as the archive was written
    mutate(segs)
    p = tmp_path / "log_map_archive_bad.json"
    p.write_text(json.dumps({"lane_segments": dict(zip(keys, segs, strict=True)), "drivable_areas": {}}))
    with pytest.raises(ValueError, match=rf"log_map_archive_bad\.json: lane_segments\[{lane}\]{field}"):
        read_av2(p)


@pytest.mark.parametrize(
    ("content", "match"),
    [
        ({"lane_segments": None}, r"field 'lane_segments' must be an object .* got null"),
        ({"lane_segments": "abc"}, r"field 'lane_segments' must be an object .* got str"),
        ({"lane_segments": 3}, r"field 'lane_segments' must be an object .* got int"),
        ({"lane_segments": {"11": 5}}, r"lane_segments\[11\]: must be a lane segment object, got int"),
        ({"lane_segments": {"11": None}}, r"lane_segments\[11\]: must be a lane segment object, got null"),
        ({"lane_segments": {}}, r"no usable lane segments"),
        ([{"lane_segments": {}}], r"no 'lane_segments' field"),
        ("not a map", r"no 'lane_segments' field"),
    ],
)
def test_malformed_archive_names_file_and_field(tmp_path, content, match):
    p = tmp_path / "log_map_archive_top.json"
    p.write_text(json.dumps(content))
    with pytest.raises(ValueError, match=r"log_map_archive_top\.json: " + match):
        read_av2(p)


def test_not_utf8_or_empty(tmp_path):
    p = tmp_path / "log_map_archive_bin.json"
    p.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe\x00")
    with pytest.raises(ValueError, match=r"log_map_archive_bin\.json: not UTF-8 text"):
        read_av2(p)
    p.write_bytes(b"")
    with pytest.raises(ValueError, match=r"log_map_archive_bin\.json: not valid JSON"):
        read_av2(p)


def test_duplicate_lane_id_names_file_and_id(tmp_path):
    segs = fixture_segments()
    data = {"lane_segments": {str(s["id"]): s for s in segs}}
    data["lane_segments"]["1011"] = {**segs[1]}  # the same id (11) under another key
    p = tmp_path / "log_map_archive_dup.json"
    p.write_text(json.dumps(data))
    with pytest.raises(ValueError, match=r"log_map_archive_dup\.json: lane id 11 appears more than once"):
        read_av2(p)


# (mutation, every skip counted, the lane ids kept). The fixture alone counts its bike lane and 13 -> 999.
BASE = {"other_lane_types": 1, "dangling_successors": 1}
ALL = [10, 11, 12, 13]
# A dropped lane's incoming link is bridged to its successors: 10 -> 12 to none, 11 -> 13 to 999 (dangling, as before).
ONE_DROPPED = {**BASE, "bridged_dropped_lanes": 1}
SKIPPED = {
    "nan boundary": (_point(2, "left", 1, "x", float("nan")), {**ONE_DROPPED, "nonfinite_polylines": 1}, [10, 11, 13]),
    "inf boundary": (_point(3, "right", 0, "y", float("inf")), {**ONE_DROPPED, "nonfinite_polylines": 1}, [10, 11, 12]),
    "one-point boundary": (
        lambda s: s[2].update(right_lane_boundary=pts([[10, -1.8]])),
        {**ONE_DROPPED, "short_polylines": 1},
        [10, 11, 13],
    ),
    "empty boundary": (_set(2, "left_lane_boundary", []), {**ONE_DROPPED, "short_polylines": 1}, [10, 11, 13]),
    "dangling predecessor": (_set(1, "predecessors", [10, 555]), {**BASE, "dangling_predecessors": 1}, ALL),
    "dangling successors": (_set(0, "successors", [11, 12, 556, 557]), {**BASE, "dangling_successors": 3}, ALL),
    "neighbour str": (_set(0, "left_neighbor_id", "left-of-10"), {**BASE, "bad_neighbor_ids": 1}, ALL),
    "neighbour float": (_set(0, "right_neighbor_id", 2.5), {**BASE, "bad_neighbor_ids": 1}, ALL),
    "neighbour list": (_set(3, "right_neighbor_id", [11]), {**BASE, "bad_neighbor_ids": 1}, ALL),
    # 13 skipped by type: 11 -> 13 now dangles, 13 -> 999 is never read
    "other lane type": (
        _set(3, "lane_type", "NON_VEHICLE"),
        {"other_lane_types": 2, "dangling_successors": 1},
        [10, 11, 12],
    ),
}


@pytest.mark.parametrize("case", list(SKIPPED))
def test_droppable_items_are_counted_and_logged(tmp_path, caplog, case):
    mutate, counted, kept = SKIPPED[case]
    segs = fixture_segments()
    mutate(segs)
    p = write_av2(tmp_path / "log_map_archive_skip.json", segs)
    with caplog.at_level(logging.DEBUG, logger="topogpt.data.maps.sources"):
        m = read_av2(p)
    assert m.skips == counted
    assert sorted(m.ids.tolist()) == kept
    if case.startswith("neighbour") or case.endswith("boundary"):
        assert "log_map_archive_skip.json" in caplog.text  # logged, naming the file


@pytest.mark.parametrize("literal", ["1e400", "1" + "0" * 400, "-" + "9" * 400])
def test_a_coordinate_too_large_for_a_float_is_counted_and_named(tmp_path, caplog, literal):
    """1e400 reads as inf; an integer of 400 digits as a Python int that no float holds (it was an OverflowError
    without a file or field): both drop the lane as non-finite, counted, and the integer is logged with its field."""
    segs = fixture_segments()
    segs[2]["left_lane_boundary"][1]["x"] = 12345.5
    p = write_av2(tmp_path / "log_map_archive_big.json", segs)
    p.write_text(p.read_text().replace('"x": 12345.5', f'"x": {literal}'))
    with caplog.at_level(logging.WARNING, logger="topogpt.data.maps.sources"):
        m = read_av2(p)
    assert m.skips == {**ONE_DROPPED, "nonfinite_polylines": 1} and sorted(m.ids.tolist()) == [10, 11, 13]
    if not literal.startswith("1e"):
        assert f"{p}: lane_segments[12].left_lane_boundary[1].x: an integer too large for a float" in caplog.text


def test_an_integer_python_refuses_to_read_names_the_file(tmp_path):
    p = write_av2(tmp_path / "log_map_archive_huge.json", fixture_segments())
    p.write_text(p.read_text().replace('"id": 10', '"id": ' + "1" * 5000, 1))
    with pytest.raises(ValueError, match=r"log_map_archive_huge\.json: JSON that cannot be read \(Exceeds the limit"):
        read_av2(p)


def test_optional_fields_default(tmp_path):
    segs = fixture_segments()
    for f in ("lane_type", "is_intersection", "left_lane_mark_type", "predecessors", "left_neighbor_id"):
        del segs[2][f]
    segs[1].update(right_lane_mark_type=None, is_intersection=None, predecessors=None, successors=None, lane_type=None)
    segs[0].update(id="10", successors=["11", 12])  # decimal strings are ids too
    m = read_av2(write_av2(tmp_path / "log_map_archive_opt.json", segs))
    idx = {int(i): k for k, i in enumerate(m.ids)}
    assert sorted(idx) == [10, 11, 12, 13]
    assert m.left_marks[idx[12]] == "unknown" and m.right_marks[idx[11]] == "unknown"
    assert not m.is_intersection[idx[12]] and not m.is_intersection[idx[11]]
    # 11 lists no successor now, 13 still names 11 as its predecessor: the link stays
    assert {(int(m.ids[u]), int(m.ids[v])) for u, v in m.edges} == {(10, 11), (10, 12), (11, 13)}


def test_lane_segments_as_a_list(tmp_path):
    p = tmp_path / "log_map_archive_list.json"
    p.write_text(json.dumps({"lane_segments": fixture_segments()}))
    assert sorted(read_av2(p).ids.tolist()) == [10, 11, 12, 13]


# ---------------------------------------------------------------------------------------------- ego poses
def test_scenario_gives_the_ego_track_as_poses(tmp_path):
    p = write_av2_scenario(tmp_path, "0b1c2d3e-aaaa", shuffle=True)  # rows in random order
    assert scenario_path(p) == p.parent / "scenario_0b1c2d3e-aaaa.parquet" and scenario_path(p).exists()
    m = read_av2(p)
    ego = drive(EGO_WAYPOINTS)
    np.testing.assert_array_equal(m.poses, ego)  # the AV's rows, in timestep order; no other track
    assert m.pose_logs == ["0b1c2d3e-aaaa"] * len(ego)
    assert m.skips == {"other_lane_types": 1, "dangling_successors": 1}
    assert read_av2(p, scenario_poses=False).poses is None
    merged = merge_lanes(m)
    np.testing.assert_array_equal(merged.poses, ego)  # merging keeps the poses
    assert merged.pose_logs == m.pose_logs


def test_map_without_scenario_has_no_poses(tmp_path):
    p = write_av2_scenario(tmp_path, "map-only", parquet=False)
    assert not scenario_path(p).exists()
    m = read_av2(p)
    assert m.poses is None and m.pose_logs is None and m.num_lanes == 4


def _columns(sid="s1", tracks=None):
    return scenario_columns(sid, default_tracks() if tracks is None else tracks)


def _write(tmp_path, cols, sid="s1", shuffle=False):
    p = write_av2_scenario(tmp_path, sid, parquet=False)
    write_scenario_parquet(scenario_path(p), cols, shuffle=shuffle)
    return p


def _av(cols) -> np.ndarray:
    return np.flatnonzero(np.asarray(cols["track_id"]) == "AV")


@pytest.mark.parametrize("column", POSE_COLUMNS)
def test_missing_column_names_file_and_column(tmp_path, column):
    cols = _columns()
    del cols[column]
    with pytest.raises(ValueError, match=rf"scenario_s1\.parquet: scenario parquet lacks column\(s\) \['{column}'\]"):
        read_av2(_write(tmp_path, cols))


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (lambda c: c.update(track_id=np.where(c["track_id"] == "AV", "ego", c["track_id"])), r"no 'AV' \(ego\) track"),
        (lambda c: c.update(position_x=c["position_x"].astype(str).astype(object)), r"'position_x' must be numeric"),
        (lambda c: c.update(heading=pa.array([[h] for h in c["heading"]])), r"'heading' must be numeric"),
        (lambda c: c.update(track_id=np.arange(len(c["track_id"]))), r"'track_id' must hold strings, has type int64"),
        (lambda c: c.update(scenario_id=np.full(len(c["timestep"]), "s2", object)), r"'scenario_id' holds \['s2'"),
        (lambda c: c["position_y"].__setitem__(_av(c), np.nan), r"'AV' track has no finite position_x / position_y"),
    ],
    ids=["no AV track", "x as strings", "heading as lists", "int track ids", "other scenario", "all AV rows NaN"],
)
def test_malformed_scenario_names_file_and_column(tmp_path, change, match):
    cols = _columns()
    change(cols)
    with pytest.raises(ValueError, match=r"scenario_s1\.parquet: .*" + match):
        read_av2(_write(tmp_path, cols))


@pytest.mark.parametrize("how", ["text", "truncated", "empty"])
def test_not_a_parquet_file(tmp_path, how):
    p = write_av2_scenario(tmp_path, "s1")
    q = scenario_path(p)
    data = q.read_bytes()
    q.write_bytes({"text": b"track_id,timestep\nAV,0\n", "truncated": data[: len(data) // 2], "empty": b""}[how])
    with pytest.raises(ValueError, match=r"scenario_s1\.parquet: not a readable parquet file"):
        read_av2(p)


def test_bad_ego_rows_are_dropped_and_counted(tmp_path, caplog):
    cols = _columns()
    av = _av(cols)
    cols["position_x"][av[[3, 50]]] = np.nan
    cols["heading"][av[7]] = np.inf
    heading = pa.array(cols["heading"], mask=np.isin(np.arange(len(cols["heading"])), av[[9]]))  # a parquet null
    cols["heading"] = heading
    row = int(av[20])
    dup = {k: v.take([row]) if isinstance(v, pa.Array) else np.asarray(v)[[row]] for k, v in cols.items()}
    dup["position_x"] = dup["position_x"] + 50.0  # a second row for timestep 20, later in the file: dropped
    cols = {
        k: pa.concat_arrays([v, dup[k]]) if isinstance(v, pa.Array) else np.concatenate([v, dup[k]])
        for k, v in cols.items()
    }
    with caplog.at_level(logging.WARNING, logger="topogpt.data.maps.sources"):
        m = read_av2(_write(tmp_path, cols))
    assert m.skips["nonfinite_ego_poses"] == 4 and m.skips["duplicate_ego_timesteps"] == 1
    ego = drive(EGO_WAYPOINTS)
    np.testing.assert_array_equal(m.poses, np.delete(ego, [3, 7, 9, 50], axis=0))
    assert "scenario_s1.parquet" in caplog.text


def test_dictionary_and_float_columns_are_read(tmp_path):
    cols = _columns()
    cols["track_id"] = pa.array(cols["track_id"].tolist()).dictionary_encode()  # pandas categoricals
    cols["timestep"] = cols["timestep"].astype(np.float32)
    cols["position_x"] = cols["position_x"].astype(np.float32)
    p = _write(tmp_path, cols, shuffle=True)
    poses, skips = read_ego_poses(scenario_path(p), "s1")
    ego = drive(EGO_WAYPOINTS)
    np.testing.assert_allclose(poses, ego, atol=1e-5)
    assert skips == {}
