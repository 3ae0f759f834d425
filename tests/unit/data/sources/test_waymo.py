"""Waymo Scenario TFRecords built by a small protobuf wire-format encoder (public field numbers)."""

import os
import struct

import numpy as np
import pytest

from topogpt.data.maps.merge import merge_lanes
from topogpt.data.maps.prepare import PrepareConfig, prepare
from topogpt.data.maps.scenes import RetrievalConfig
from topogpt.data.maps.sources.waymo import _crc32c_small, crc32c, iter_tfrecord, masked_crc32c, read_waymo


# ------------------------------------------------------------------ wire-format encoder
def varint(v: int) -> bytes:
    v &= (1 << 64) - 1
    out = bytearray()
    while True:
        b = v & 0x7F
        v >>= 7
        out.append(b | (0x80 if v else 0))
        if not v:
            return bytes(out)


def key(field: int, wt: int) -> bytes:
    return varint(field << 3 | wt)


def f_varint(field, v):
    return key(field, 0) + varint(v)


def f_double(field, v):
    return key(field, 1) + struct.pack("<d", v)


def f_float(field, v):
    return key(field, 5) + struct.pack("<f", v)


def f_bytes(field, b: bytes):
    return key(field, 2) + varint(len(b)) + b


def f_packed(field, ints):
    return f_bytes(field, b"".join(varint(i) for i in ints))


def map_point(x, y, z=0.0):
    return f_double(1, x) + f_double(2, y) + f_double(3, z)


def lane_feature(fid, pts, entry=(), exit_=(), lane_type=2, packed=True):
    lane = f_varint(2, lane_type)  # LaneCenter.type
    lane += b"".join(f_bytes(8, map_point(*p)) for p in pts)
    if packed:
        lane += (f_packed(9, entry) if entry else b"") + (f_packed(10, exit_) if exit_ else b"")
    else:
        lane += b"".join(f_varint(9, e) for e in entry) + b"".join(f_varint(10, e) for e in exit_)
    return f_varint(1, fid) + f_bytes(3, lane)


def road_line_feature(fid, pts):
    return f_varint(1, fid) + f_bytes(4, f_varint(1, 1) + b"".join(f_bytes(2, map_point(*p)) for p in pts))


def track(tid, states):
    body = f_varint(1, tid) + f_varint(2, 1)
    for x, y, h, valid in states:
        s = f_double(2, x) + f_double(3, y) + f_double(4, 0.0) + f_float(8, h) + f_varint(11, int(valid))
        body += f_bytes(3, s)
    return body


def scenario(sid: str, features: list[bytes], tracks: list[bytes], sdc: int) -> bytes:
    msg = b"".join(f_double(1, t * 0.1) for t in range(3))
    msg += b"".join(f_bytes(2, t) for t in tracks)
    msg += f_bytes(5, sid.encode()) + f_varint(6, sdc)
    msg += b"".join(f_bytes(8, f) for f in features)
    return msg


def tfrecord(records: list[bytes]) -> bytes:
    out = b""
    for r in records:
        head = struct.pack("<Q", len(r))
        out += head + struct.pack("<I", masked_crc32c(head)) + r + struct.pack("<I", masked_crc32c(r))
    return out


def fixture_scenario(sid="scn-a", packed=True) -> bytes:
    line = lambda x0, x1, y: [(x, y) for x in np.linspace(x0, x1, 6)]  # noqa: E731
    feats = [
        lane_feature(11, line(0, 50, 0), exit_=[12, 13], packed=packed),
        lane_feature(12, line(50, 100, 0), entry=[11], packed=packed),
        lane_feature(13, [(50, 0), (75, 10), (100, 30)], entry=[11], exit_=[404], packed=packed),
        lane_feature(14, line(0, 50, 8), lane_type=3),  # bike lane
        road_line_feature(90, line(0, 100, 2)),
    ]
    other = track(7, [(5.0, 5.0, 0.0, True)])
    sdc = track(8, [(x, 0.2, 0.1, x != 30) for x in range(0, 60, 2)])
    return scenario(sid, feats, [other, sdc], sdc=1)


# ------------------------------------------------------------------ tests
def test_crc32c_known_vector_and_large():
    assert crc32c(b"123456789") == 0xE3069283
    data = os.urandom(70_000)
    assert crc32c(data) == _crc32c_small(data) ^ 0xFFFFFFFF


@pytest.mark.parametrize("packed", [True, False])
def test_read_fixture(tmp_path, packed):
    p = tmp_path / "training.tfrecord-00000-of-01000"
    p.write_bytes(tfrecord([fixture_scenario("scn-a", packed), fixture_scenario("scn-b", packed)]))
    maps = list(read_waymo(p))
    assert [m.name for m in maps] == ["scn-a", "scn-b"]
    m = maps[0]
    assert m.ids.tolist() == [11, 12, 13]
    assert {(int(m.ids[u]), int(m.ids[v])) for u, v in m.edges} == {(11, 12), (11, 13)}
    assert m.skips["bike_lanes"] == 1 and m.skips["dangling_successors"] == 1
    np.testing.assert_allclose(m.lanes[0][[0, -1]], [[0, 0], [50, 0]])
    assert m.poses.shape == (29, 3)  # the one invalid state dropped
    np.testing.assert_allclose(m.poses[:, 1:], [[0.2, 0.1]] * 29, rtol=1e-6)
    assert merge_lanes(m).count_forks_merges() == (1, 0)


def test_bad_crc_and_truncation(tmp_path):
    raw = bytearray(tfrecord([fixture_scenario()]))
    bad = bytearray(raw)
    bad[40] ^= 0xFF
    (tmp_path / "bad.tfrecord").write_bytes(bytes(bad))
    with pytest.raises(ValueError, match="bad.tfrecord: record 0: bad data CRC"):
        list(read_waymo(tmp_path / "bad.tfrecord"))
    (tmp_path / "cut.tfrecord").write_bytes(bytes(raw[:-10]))
    with pytest.raises(ValueError, match="cut.tfrecord: record 0: truncated"):
        list(iter_tfrecord(tmp_path / "cut.tfrecord"))
    hdr = bytearray(raw)
    hdr[2] ^= 0x01
    (tmp_path / "hdr.tfrecord").write_bytes(bytes(hdr))
    with pytest.raises(ValueError, match="bad length CRC"):
        list(iter_tfrecord(tmp_path / "hdr.tfrecord"))


def test_malformed_protobuf(tmp_path):
    (tmp_path / "junk.tfrecord").write_bytes(tfrecord([b"\x42\xff\xff\xff\x0f" + b"x" * 10]))
    with pytest.raises(ValueError, match="junk.tfrecord: record 0.*malformed Scenario"):
        list(read_waymo(tmp_path / "junk.tfrecord"))


def test_nan_and_short_lanes_counted(tmp_path):
    feats = [
        lane_feature(1, [(0, 0), (np.nan, 1), (10, 0)]),
        lane_feature(2, [(5, 5)]),
        lane_feature(3, [(0, 0), (30, 0)]),
    ]
    sc = scenario("s", feats, [track(1, [(1.0, 0.0, 0.0, True)])], sdc=0)
    (tmp_path / "x.tfrecord").write_bytes(tfrecord([sc]))
    (m,) = read_waymo(tmp_path / "x.tfrecord")
    assert m.ids.tolist() == [3]
    assert m.skips["nonfinite_polylines"] == 1 and m.skips["short_polylines"] == 1


def test_prepare_waymo_splits_by_scenario(tmp_path):
    p = tmp_path / "validation.tfrecord-00000-of-00001"
    p.write_bytes(tfrecord([fixture_scenario("scn-a"), fixture_scenario("scn-b")]))
    stats = prepare(
        PrepareConfig(
            source="waymo",
            paths=[str(p)],
            output_dir=str(tmp_path / "out"),
            splits={"validation": ["scn-b"]},
            scene=RetrievalConfig(min_pose_distance=10.0),
            num_workers=1,
        )
    )
    assert stats["splits"]["train"]["scenes"] == stats["splits"]["validation"]["scenes"] == 6  # 58 m of SDC travel
    assert stats["pose_sources"] == {"logs": 2}  # the SDC tracks


# ------------------------------------------------------------------ malformed files: errors naming file and element
def test_empty_file_is_an_error(tmp_path):
    (tmp_path / "empty.tfrecord").write_bytes(b"")
    with pytest.raises(ValueError, match=r"empty.tfrecord: empty file \(0 bytes\)"):
        list(read_waymo(tmp_path / "empty.tfrecord"))


def test_not_a_tfrecord(tmp_path):
    import gzip

    (tmp_path / "text.tfrecord").write_bytes(b"scenario_id,x,y\n" * 20)
    with pytest.raises(ValueError, match=r"text.tfrecord: record 0: bad length CRC \(not a TFRecord file"):
        list(read_waymo(tmp_path / "text.tfrecord"))
    (tmp_path / "z.tfrecord").write_bytes(gzip.compress(tfrecord([fixture_scenario()])))
    with pytest.raises(ValueError, match="z.tfrecord: gzip-compressed"):
        list(read_waymo(tmp_path / "z.tfrecord"))


def test_length_past_the_end_is_not_read(tmp_path):
    raw = bytearray(tfrecord([fixture_scenario()]))
    raw[0:8] = struct.pack("<Q", 1 << 60)  # without the CRC check, a length that would exhaust memory
    (tmp_path / "huge.tfrecord").write_bytes(bytes(raw))
    with pytest.raises(ValueError, match=r"huge.tfrecord: record 0: truncated \(1152921504606846976 bytes"):
        list(iter_tfrecord(tmp_path / "huge.tfrecord", check_crc=False))
    # a second record cut short names that record
    two = tfrecord([fixture_scenario("a"), fixture_scenario("b")])
    (tmp_path / "cut2.tfrecord").write_bytes(two[:-30])
    with pytest.raises(ValueError, match="cut2.tfrecord: record 1: truncated"):
        list(read_waymo(tmp_path / "cut2.tfrecord"))


def test_record_that_is_not_a_scenario(tmp_path):
    (tmp_path / "other.tfrecord").write_bytes(tfrecord([f_varint(1, 7) + f_bytes(2, b"features")]))
    with pytest.raises(ValueError, match=r"other.tfrecord: record 0: .*not a Waymo Scenario"):
        list(read_waymo(tmp_path / "other.tfrecord"))


@pytest.mark.parametrize(
    ("feature", "match"),
    [
        (f_varint(1, 5) + f_varint(3, 9), r"map_features\[0\] \(id 5\).lane \(.*varint where a message"),
        (f_varint(1, 6) + f_bytes(3, f_bytes(8, f_varint(1, 3))), r"map_features\[0\] \(id 6\).lane \(polyline\[0\].x"),
        (
            f_varint(1, 8) + f_bytes(3, f_bytes(8, b"\x09\x00")),
            r"map_features\[0\] \(id 8\).lane \(polyline\[0\]: trunc",
        ),
    ],
    ids=["lane-varint", "point-x-varint", "point-truncated"],
)
def test_malformed_field_named(tmp_path, feature, match):
    sc = scenario("scn-z", [feature], [track(1, [(1.0, 0.0, 0.0, True)])], sdc=0)
    (tmp_path / "m.tfrecord").write_bytes(tfrecord([sc]))
    with pytest.raises(
        ValueError, match=r"m.tfrecord: record 0 \(scenario scn-z\): malformed Scenario protobuf at " + match
    ):
        list(read_waymo(tmp_path / "m.tfrecord"))


def test_bad_sdc_state_named_and_nan_states_counted(tmp_path):
    bad_state = f_bytes(3, f_varint(2, 4) + f_varint(11, 1))  # center_x as a varint
    sc = scenario("scn-s", [lane_feature(1, [(0, 0), (30, 0)])], [f_varint(1, 1) + bad_state], sdc=0)
    (tmp_path / "s.tfrecord").write_bytes(tfrecord([sc]))
    with pytest.raises(
        ValueError, match=r"scn-s\): malformed Scenario protobuf at tracks \(tracks\[0\].states\[0\].center_x"
    ):
        list(read_waymo(tmp_path / "s.tfrecord"))
    states = [(1.0, 0.0, 0.0, True), (np.nan, 0.0, 0.0, True), (3.0, 0.0, 0.0, True)]
    sc = scenario("scn-n", [lane_feature(1, [(0, 0), (30, 0)])], [track(1, states)], sdc=0)
    (tmp_path / "n.tfrecord").write_bytes(tfrecord([sc]))
    (m,) = read_waymo(tmp_path / "n.tfrecord")
    assert len(m.poses) == 2 and m.skips["nonfinite_sdc_states"] == 1


def test_scenario_without_lanes_or_sdc_counted(tmp_path):
    sc = scenario("scn-e", [road_line_feature(90, [(0, 0), (10, 0)])], [track(1, [(1.0, 0.0, 0.0, True)])], sdc=5)
    (tmp_path / "e.tfrecord").write_bytes(tfrecord([sc]))
    (m,) = read_waymo(tmp_path / "e.tfrecord")
    assert m.num_lanes == 0 and m.skips == {"scenarios_without_lanes": 1, "scenarios_without_sdc_poses": 1}


def test_lane_links_to_missing_lanes_counted(tmp_path):
    feats = [lane_feature(1, [(0, 0), (30, 0)], entry=[77], exit_=[2, 88]), lane_feature(2, [(30, 0), (60, 0)])]
    sc = scenario("scn-l", feats, [track(1, [(1.0, 0.0, 0.0, True)])], sdc=0)
    (tmp_path / "l.tfrecord").write_bytes(tfrecord([sc]))
    (m,) = read_waymo(tmp_path / "l.tfrecord")
    assert m.edges.tolist() == [[0, 1]]
    assert m.skips["dangling_successors"] == 1 and m.skips["dangling_predecessors"] == 1
