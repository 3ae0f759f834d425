import sqlite3

import numpy as np
import pytest
import shapely

from topogpt.data.maps.merge import merge_lanes
from topogpt.data.maps.prepare import PrepareConfig, prepare
from topogpt.data.maps.scenes import RetrievalConfig
from topogpt.data.maps.sources.nuplan import (
    CONNECTOR_ID_OFFSET,
    gpkg_header,
    parse_gpkg_geometry,
    read_ego_poses,
    read_nuplan,
)


def gp(geom, envelope=True) -> bytes:
    """GeoPackage binary: header (with an xy envelope, code 1, when asked) + WKB."""
    if not envelope:
        return gpkg_header(32631) + shapely.to_wkb(geom)
    import struct

    minx, miny, maxx, maxy = geom.bounds
    flags = 0b1 | (1 << 1)
    return (
        b"GP"
        + bytes([0, flags])
        + struct.pack("<i", 32631)
        + struct.pack("<4d", minx, maxx, miny, maxy)
        + shapely.to_wkb(geom)
    )


def write_gpkg(path, *, drop_layer=None, bad_blob=False):
    """A small nuPlan-style map GeoPackage: lanes 1 -> connector 100 -> lane 2, lane 1 -> connector 101 -> lane 3."""
    db = sqlite3.connect(path)
    db.executescript(
        """
        create table gpkg_spatial_ref_sys (srs_name text, srs_id integer primary key, organization text,
            organization_coordsys_id integer, definition text, description text);
        create table gpkg_contents (table_name text primary key, data_type text, identifier text, description text,
            last_change datetime, min_x double, min_y double, max_x double, max_y double, srs_id integer);
        create table gpkg_geometry_columns (table_name text, column_name text, geometry_type_name text,
            srs_id integer, z tinyint, m tinyint);
        insert into gpkg_spatial_ref_sys values ('WGS 84 / UTM zone 31N', 32631, 'EPSG', 32631, 'undefined', '');
        create table lanes_polygons (fid integer primary key, lane_fid text, lane_group_fid text,
            left_boundary_fid text, right_boundary_fid text, speed_limit_mps real, geom blob);
        create table lane_connectors (fid integer primary key, exit_lane_fid text, entry_lane_fid text,
            intersection_fid text, geom blob);
        create table baseline_paths (fid integer primary key, lane_fid text, lane_connector_fid text,
            path_type_fid integer, geom blob);
        create table boundaries (fid integer primary key, boundary_type_fid integer, geom blob);
        """
    )
    for t, kind in (
        ("lanes_polygons", "POLYGON"),
        ("lane_connectors", "POLYGON"),
        ("baseline_paths", "LINESTRING"),
        ("boundaries", "LINESTRING"),
    ):
        db.execute(
            "insert into gpkg_contents (table_name, data_type, identifier, srs_id) values (?, 'features', ?, 32631)",
            (t, t),
        )
        db.execute("insert into gpkg_geometry_columns values (?, 'geom', ?, 32631, 0, 0)", (t, kind))
    x0 = 600000.0  # UTM-like coordinates
    lanes = {1: [(x0, 0), (x0 + 30, 0)], 2: [(x0 + 40, 0), (x0 + 70, 0)], 3: [(x0 + 40, 10), (x0 + 70, 25)]}
    conns = {100: (1, 2, [(x0 + 30, 0), (x0 + 40, 0)]), 101: (1, 3, [(x0 + 30, 0), (x0 + 35, 4), (x0 + 40, 10)])}
    for lid, line in lanes.items():
        poly = shapely.LineString(line).buffer(1.75, cap_style="flat")
        db.execute(
            "insert into lanes_polygons values (?, ?, 7, ?, ?, 13.4, ?)",
            (lid + 50, str(lid), str(lid * 10), str(lid * 10 + 1), gp(poly)),
        )
        arr = np.array(line, float)
        for off, bfid in ((1.75, lid * 10), (-1.75, lid * 10 + 1)):
            db.execute(
                "insert into boundaries values (?, 2, ?)",
                (bfid, gp(shapely.LineString(arr + [0, off]), envelope=False)),
            )
    for cid, (ex, en, line) in conns.items():
        db.execute(
            "insert into lane_connectors values (?, ?, ?, '5', ?)",
            (cid, str(ex), str(en), gp(shapely.LineString(line).buffer(1.5))),
        )
    fid = 1
    for lid, line in lanes.items():
        blob = b"GP\x00\x01garbage" if (bad_blob and lid == 2) else gp(shapely.LineString(line))
        db.execute("insert into baseline_paths values (?, ?, NULL, 0, ?)", (fid, str(lid), blob))
        fid += 1
    for cid, (_, _, line) in conns.items():
        db.execute(
            "insert into baseline_paths values (?, NULL, ?, 0, ?)", (fid, str(cid), gp(shapely.LineString(line)))
        )
        fid += 1
    if drop_layer:
        db.execute(f"drop table {drop_layer}")
    db.commit()
    db.close()
    return path


def write_log_db(path, n=60):
    db = sqlite3.connect(path)
    db.execute(
        "create table ego_pose (token blob, timestamp integer, x real, y real, z real,"
        " qw real, qx real, qy real, qz real)"
    )
    yaw = 0.3
    for i in range(n):
        db.execute(
            "insert into ego_pose values (?, ?, ?, ?, 0, ?, 0, 0, ?)",
            (bytes([i]), 1000 * (n - i), 600000.0 + 70 - i, 0.5, np.cos(yaw / 2), np.sin(yaw / 2)),
        )
    db.commit()
    db.close()
    return path


def test_geometry_blob_roundtrip():
    line = shapely.LineString([(0, 0), (1, 2), (3, 3)])
    for env in (True, False):
        assert parse_gpkg_geometry(gp(line, envelope=env)).equals(line)
    with pytest.raises(ValueError, match="magic"):
        parse_gpkg_geometry(b"XX\x00\x01" + b"\x00" * 8, "t")


def test_read_fixture(tmp_path):
    p = write_gpkg(tmp_path / "map.gpkg")
    m = read_nuplan(p)
    c0, c1 = CONNECTOR_ID_OFFSET + 100, CONNECTOR_ID_OFFSET + 101
    assert sorted(m.ids.tolist()) == sorted([1, 2, 3, c0, c1])
    e = {(int(m.ids[u]), int(m.ids[v])) for u, v in m.edges}
    assert e == {(1, c0), (c0, 2), (1, c1), (c1, 3)}
    idx = {int(i): k for k, i in enumerate(m.ids)}
    np.testing.assert_allclose(m.left[idx[1]][:, 1], 1.75)
    assert m.left_marks[idx[1]] == "2"
    assert m.is_intersection[idx[c0]] and not m.is_intersection[idx[1]]
    g = merge_lanes(m)
    assert g.num_lanes == 3  # 1 | c0+2 | c1+3
    assert g.count_forks_merges() == (1, 0)


@pytest.mark.parametrize("layer", ["baseline_paths", "lane_connectors", "lanes_polygons"])
def test_missing_layer(tmp_path, layer):
    p = write_gpkg(tmp_path / "map.gpkg", drop_layer=layer)
    with pytest.raises(ValueError, match=f"map.gpkg.*missing layer '{layer}'"):
        read_nuplan(p)


def test_bad_geometry_names_row(tmp_path):
    p = write_gpkg(tmp_path / "map.gpkg", bad_blob=True)
    with pytest.raises(ValueError, match="baseline_paths fid 2"):
        read_nuplan(p)


def test_not_sqlite(tmp_path):
    p = tmp_path / "map.gpkg"
    p.write_bytes(b"hello, not a database" * 100)
    with pytest.raises(ValueError, match="map.gpkg"):
        read_nuplan(p)


def test_logs_give_poses_and_prepare(tmp_path):
    p = write_gpkg(tmp_path / "map.gpkg")
    lg = write_log_db(tmp_path / "2021.05.12.log.db")
    poses = read_ego_poses(lg)
    assert poses.shape == (60, 3)
    assert poses[0, 0] < poses[-1, 0]  # sorted by timestamp
    np.testing.assert_allclose(poses[:, 2], 0.3, atol=1e-9)
    maps = read_nuplan(p, logs=[lg])
    assert [m.name for m in maps] == ["2021.05.12.log"] and len(maps[0].poses) == 60
    stats = prepare(
        PrepareConfig(
            source="nuplan",
            paths=[str(p)],
            log_paths=[str(tmp_path / "*.db")],
            output_dir=str(tmp_path / "out"),
            splits={},
            scene=RetrievalConfig(min_pose_distance=10.0),
            num_workers=1,
        )
    )
    assert stats["scenes"] == 6  # 59 m of travel, one pose every 10 m
    assert stats["maps"][0]["pose_source"] == "logs" and stats["pose_sources"] == {"logs": 1}


# ------------------------------------------------------------------ damaged files: errors naming file, layer, row
def _edit(path, *sql):
    db = sqlite3.connect(path)
    for q in sql:
        db.execute(q)
    db.commit()
    db.close()
    return path


def test_corrupted_text_bytes_named(tmp_path):
    """Bytes of a text cell overwritten in the file (not UTF-8 any more): the layer, row and column are named."""
    p = write_gpkg(tmp_path / "map.gpkg")
    _edit(p, "update lanes_polygons set left_boundary_fid = 'MARKER-MARKER' where fid = 52")
    raw = p.read_bytes()
    assert raw.count(b"MARKER-MARKER") == 1
    p.write_bytes(raw.replace(b"MARKER-MARKER", b"\xff\xfe" * 6 + b"\xff"))
    match = r"map.gpkg: layer 'lanes_polygons': unreadable .*row fid 52, column 'left_boundary_fid': not UTF-8 text"
    with pytest.raises(ValueError, match=match):
        read_nuplan(p)


def test_corrupted_bytes_anywhere_end_in_a_named_error(tmp_path):
    """32 random bytes over every part of the file: the read succeeds or raises ValueError naming the file."""
    import random

    good = write_gpkg(tmp_path / "good.gpkg").read_bytes()
    p = tmp_path / "map.gpkg"
    errors = 0
    for seed in range(200):
        rng = random.Random(seed)
        b = bytearray(good)
        start = rng.randrange(100, len(b) - 64)
        b[start : start + 32] = bytes(rng.randrange(256) for _ in range(32))
        p.write_bytes(bytes(b))
        try:
            read_nuplan(p)
        except ValueError as e:
            assert str(p) in str(e), str(e)
            errors += 1
    assert errors >= 10  # the damage was seen (most blocks land in free space or coordinates)


def test_truncated_file(tmp_path):
    p = write_gpkg(tmp_path / "map.gpkg")
    raw = p.read_bytes()
    p.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ValueError, match=r"map.gpkg: .*(damaged|malformed)"):
        read_nuplan(p)


def test_missing_column(tmp_path):
    p = _edit(write_gpkg(tmp_path / "map.gpkg"), "alter table lane_connectors drop column exit_lane_fid")
    with pytest.raises(ValueError, match=r"map.gpkg: layer 'lane_connectors' lacks column\(s\) \['exit_lane_fid'\]"):
        read_nuplan(p)


@pytest.mark.parametrize(
    ("sql", "match"),
    [
        (
            "update lane_connectors set exit_lane_fid = 'abc' where fid = 100",
            r"lane_connectors fid 100: column 'exit_lane_fid': 'abc'",
        ),
        ("update baseline_paths set lane_fid = '1.5' where fid = 2", r"baseline_paths fid 2: column 'lane_fid': '1.5'"),
        (
            "update lanes_polygons set left_boundary_fid = 'x' where fid = 53",
            r"lanes_polygons fid 53: column 'left_boundary_fid'",
        ),
    ],
    ids=["connector-exit", "path-lane", "lane-boundary"],
)
def test_id_that_is_not_an_integer(tmp_path, sql, match):
    p = _edit(write_gpkg(tmp_path / "map.gpkg"), sql)
    with pytest.raises(ValueError, match=r"map.gpkg: " + match + ".* is not an integer id"):
        read_nuplan(p)


def test_geometry_of_the_wrong_kind(tmp_path):
    p = _edit(
        write_gpkg(tmp_path / "map.gpkg"), "update baseline_paths set geom = 'LINESTRING (0 0, 1 1)' where fid = 3"
    )
    with pytest.raises(ValueError, match=r"baseline_paths fid 3: not a GeoPackage geometry blob \(a str value\)"):
        read_nuplan(p)
    poly = shapely.Polygon([(0, 0), (1, 0), (1, 1)])
    db = sqlite3.connect(p)
    db.execute("update baseline_paths set geom = ? where fid = 3", (gp(shapely.LineString([(0, 0), (1, 1)])),))
    db.execute("update boundaries set geom = ? where fid = 20", (gp(poly),))
    db.commit()
    db.close()
    with pytest.raises(ValueError, match=r"boundaries fid 20: expected a LineString, got Polygon"):
        read_nuplan(p)


def test_nan_coordinates_counted(tmp_path):
    p = write_gpkg(tmp_path / "map.gpkg")
    db = sqlite3.connect(p)
    nan_line = gp(shapely.LineString([(600040.0, 10.0), (np.nan, 17.0), (600070.0, 25.0)]))
    db.execute("update baseline_paths set geom = ? where fid = 3", (nan_line,))  # lane 3's centerline
    db.execute("update boundaries set geom = ? where fid = 10", (nan_line,))  # lane 1's left boundary
    db.commit()
    db.close()
    m = read_nuplan(p)
    assert 3 not in m.ids.tolist() and m.skips["nonfinite_polylines"] == 1
    assert m.skips["nonfinite_boundaries"] == 1
    idx = {int(i): k for k, i in enumerate(m.ids)}
    assert len(m.left[idx[1]]) == 0 and len(m.right[idx[1]]) == 2  # the lane stays, without its bad boundary


def test_references_to_missing_rows_counted(tmp_path):
    p = _edit(
        write_gpkg(tmp_path / "map.gpkg"),
        "insert into lane_connectors values (102, '77', '2', '5', NULL)",  # leaves lane 77: there is none
        "insert into lane_connectors values (103, '2', '78', '5', NULL)",  # enters lane 78: there is none
        "update lanes_polygons set left_boundary_fid = '999' where fid = 51",
        "insert into baseline_paths values (9, '66', NULL, 0, NULL)",  # the path of lane 66: there is none
        "insert into baseline_paths values (10, '1', NULL, 0, NULL)",  # a second path of lane 1
    )
    m = read_nuplan(p)
    assert m.skips["connectors_from_missing_lanes"] == 1 and m.skips["dangling_successors"] == 1
    assert m.skips["missing_boundaries"] == 1 and m.skips["baseline_paths_of_missing_lanes"] == 1
    assert m.skips["duplicate_baseline_paths"] == 1
    e = {(int(m.ids[u]), int(m.ids[v])) for u, v in m.edges}
    c0, c1 = CONNECTOR_ID_OFFSET + 100, CONNECTOR_ID_OFFSET + 101
    assert e == {(1, c0), (c0, 2), (1, c1), (c1, 3)}  # what can be kept is kept


def test_damaged_log_database(tmp_path):
    lg = _edit(write_log_db(tmp_path / "a.log.db"), "alter table ego_pose drop column qz")
    with pytest.raises(ValueError, match=r"a.log.db: layer 'ego_pose' lacks column\(s\) \['qz'\]"):
        read_ego_poses(lg)
    lg = _edit(write_log_db(tmp_path / "b.log.db"), "update ego_pose set x = NULL where timestamp = 1000")
    maps = read_nuplan(write_gpkg(tmp_path / "map.gpkg"), logs=[lg])
    assert len(maps[0].poses) == 59 and maps[0].skips["nonfinite_ego_poses"] == 1
    lg = tmp_path / "c.log.db"
    lg.write_bytes(b"not a database" * 200)
    with pytest.raises(ValueError, match="c.log.db: not an SQLite"):
        read_ego_poses(lg)
