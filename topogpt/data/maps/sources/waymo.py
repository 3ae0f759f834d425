"""Waymo Open Motion reader: Scenario TFRecords without TensorFlow or generated protobuf code.

TFRecord framing, per record: uint64 length (little endian), uint32 masked CRC32C of those 8 bytes,
`length` bytes of data, uint32 masked CRC32C of the data; mask(c) = ((c >> 15) | (c << 17)) + 0xa282ead8.

Protobuf wire format, decoded by a small reader (field numbers of the public scenario.proto /
map.proto):

    Scenario:     1 timestamps_seconds, 2 tracks (Track), 5 scenario_id, 6 sdc_track_index,
                  8 map_features (MapFeature)
    Track:        1 id, 2 object_type, 3 states (ObjectState)
    ObjectState:  2 center_x, 3 center_y (double), 8 heading (float), 11 valid (bool)
    MapFeature:   1 id (int64), 3 lane (LaneCenter); 4 road_line, 5 road_edge, ... ignored
    LaneCenter:   2 type (1 freeway, 2 surface street, 3 bike lane), 8 polyline (MapPoint),
                  9 entry_lanes, 10 exit_lanes (int64, packed), 13/14 left/right boundaries (ignored)
    MapPoint:     1 x, 2 y, 3 z (double)

Every scenario becomes one GlobalMap named by its scenario_id, with the SDC's valid states as ego
poses (subsampled by scenes.py). Exit lanes are successors; entry lanes add the same edges from the
other side. Bike lanes are dropped (counted).

Bad input raises ValueError naming the file, the record and, inside a record, the element and field:
an empty file (a Waymo shard always holds scenarios; an empty one is a failed download or copy), a
gzip-compressed one, a truncated record, a length or data CRC mismatch (also what a file that is
not a TFRecord gives), a record that is not a Scenario, a malformed protobuf field. Counted skips
(`skips`, logged): bike lanes, non-finite or short lane polylines and links to missing lanes (by
GlobalMap.build), non-finite SDC states, scenarios without SDC poses or without lanes.
"""

from __future__ import annotations

import logging
import os
import struct
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from topogpt.data.maps.sources.base import GlobalMap, _count

log = logging.getLogger(__name__)

# ---------------------------------------------------------------------------------------------- CRC32C
_POLY = 0x82F63B78  # Castagnoli, reflected


def _make_table() -> np.ndarray:
    t = np.arange(256, dtype=np.uint32)
    for _ in range(8):
        t = np.where(t & 1, (t >> 1) ^ np.uint32(_POLY), t >> 1).astype(np.uint32)
    return t


_TABLE = _make_table()
_TABLE_LIST = _TABLE.tolist()
_CHUNK = 1024
_SHIFT_TABLES: np.ndarray | None = None  # (4, 256): state byte k -> state after _CHUNK zero bytes


def _advance_zeros(states: np.ndarray, n: int) -> np.ndarray:
    s = states.astype(np.uint32)
    for _ in range(n):
        s = _TABLE[s & 0xFF] ^ (s >> 8)
    return s


def _shift_tables() -> np.ndarray:
    global _SHIFT_TABLES
    if _SHIFT_TABLES is None:
        b = np.arange(256, dtype=np.uint32)
        _SHIFT_TABLES = np.stack([_advance_zeros(b << np.uint32(8 * k), _CHUNK) for k in range(4)])
    return _SHIFT_TABLES


def _crc32c_small(data: bytes, crc: int = 0xFFFFFFFF) -> int:
    t = _TABLE_LIST
    for b in data:
        crc = t[(crc ^ b) & 0xFF] ^ (crc >> 8)
    return crc


def crc32c(data: bytes) -> int:
    """CRC-32C (Castagnoli) of `data`.

    Large inputs are split into 1 KiB chunks whose (linear, zero-start) CRC registers are computed
    together, one vectorised step per byte position, then chained with a precomputed "advance by
    one chunk" map; the initial register is folded into the first four bytes.
    """
    n = len(data)
    if n < 16 * _CHUNK:
        return _crc32c_small(data) ^ 0xFFFFFFFF
    buf = np.frombuffer(data, dtype=np.uint8).copy()
    buf[:4] ^= 0xFF  # init 0xFFFFFFFF == zero init with the first 4 bytes inverted (reflected CRC)
    pad = (-n) % _CHUNK
    if pad:
        buf = np.concatenate([np.zeros(pad, np.uint8), buf])  # leading zeros keep a zero register at zero
    blocks = buf.reshape(-1, _CHUNK)  # (C, L)
    s = np.zeros(len(blocks), dtype=np.uint32)
    for i in range(_CHUNK):
        s = _TABLE[(s ^ blocks[:, i]) & 0xFF] ^ (s >> 8)
    sh = _shift_tables()
    crc = 0
    for r in s.tolist():
        crc = int(sh[0, crc & 0xFF] ^ sh[1, (crc >> 8) & 0xFF] ^ sh[2, (crc >> 16) & 0xFF] ^ sh[3, crc >> 24]) ^ r
    return crc ^ 0xFFFFFFFF


def masked_crc32c(data: bytes) -> int:
    c = crc32c(data)
    return (((c >> 15) | (c << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def iter_tfrecord(path: str | Path, check_crc: bool = True) -> Iterator[bytes]:
    """The records of a TFRecord file.

    An empty file, a gzip-compressed one, a truncated record or a bad CRC raises ValueError naming the
    file and the record (a file that is not a TFRecord fails the first length CRC).
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"TFRecord not found: {path}")
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        if size == 0:
            raise ValueError(f"{path}: empty file (0 bytes), no records: a failed download or copy?")
        if f.read(2) == b"\x1f\x8b":
            raise ValueError(f"{path}: gzip-compressed; decompress it first (gunzip) or give the uncompressed file")
        f.seek(0)
        i = 0
        while True:
            head = f.read(12)
            if not head:
                return
            if len(head) < 12:
                raise ValueError(f"{path}: record {i}: truncated header ({len(head)} of 12 bytes)")
            (length,) = struct.unpack("<Q", head[:8])
            (len_crc,) = struct.unpack("<I", head[8:])
            if check_crc and masked_crc32c(head[:8]) != len_crc:
                what = "not a TFRecord file, or a damaged one" if i == 0 else "damaged file"
                raise ValueError(f"{path}: record {i}: bad length CRC ({what})")
            left = size - f.tell()
            if length + 4 > left:  # never read (or allocate) past the end of the file
                raise ValueError(f"{path}: record {i}: truncated ({length} bytes of data + CRC announced, {left} left)")
            data = f.read(length)
            tail = f.read(4)
            if len(data) < length or len(tail) < 4:
                raise ValueError(f"{path}: record {i}: truncated data ({len(data)} of {length} bytes)")
            if check_crc and masked_crc32c(data) != struct.unpack("<I", tail)[0]:
                raise ValueError(f"{path}: record {i}: bad data CRC (corrupt file?)")
            yield data
            i += 1


# ---------------------------------------------------------------------------------------------- protobuf
def _varint(buf: bytes, pos: int) -> tuple[int, int]:
    result = shift = 0
    while True:
        if pos >= len(buf):
            raise ValueError("truncated varint")
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, pos
        shift += 7
        if shift > 63:
            raise ValueError("varint too long")


def parse_message(buf: bytes) -> dict[int, list]:
    """Wire-decode one message: field number -> list of values (int for varints, bytes otherwise)."""
    out: dict[int, list] = {}
    pos, n = 0, len(buf)
    while pos < n:
        key, pos = _varint(buf, pos)
        field, wt = key >> 3, key & 7
        if wt == 0:
            v, pos = _varint(buf, pos)
        elif wt == 1:
            v, pos = buf[pos : pos + 8], pos + 8
        elif wt == 2:
            ln, pos = _varint(buf, pos)
            v, pos = buf[pos : pos + ln], pos + ln
        elif wt == 5:
            v, pos = buf[pos : pos + 4], pos + 4
        else:
            raise ValueError(f"unsupported wire type {wt} (field {field})")
        if pos > n:
            raise ValueError(f"truncated field {field}")
        out.setdefault(field, []).append(v)
    return out


def _ints(values: list) -> list[int]:
    """Repeated int64, packed (bytes) or not (ints)."""
    out: list[int] = []
    for v in values:
        if isinstance(v, int):
            out.append(v)
        else:
            pos = 0
            while pos < len(v):
                x, pos = _varint(v, pos)
                out.append(x)
    return [x - (1 << 64) if x >= 1 << 63 else x for x in out]


_POINT = np.dtype([("k1", "u1"), ("x", "<f8"), ("k2", "u1"), ("y", "<f8"), ("k3", "u1"), ("z", "<f8")])


def _points(values: list[bytes]) -> np.ndarray:
    """(N, 2) x, y of repeated MapPoint; vectorised when every point is the plain 27-byte x, y, z encoding."""
    if not values:
        return np.zeros((0, 2))
    if all(isinstance(v, bytes) and len(v) == 27 for v in values):
        arr = np.frombuffer(b"".join(values), dtype=_POINT)
        if (arr["k1"] == 0x09).all() and (arr["k2"] == 0x11).all() and (arr["k3"] == 0x19).all():
            return np.stack([arr["x"], arr["y"]], axis=1).astype(np.float64)
    pts = []
    for k, v in enumerate(values):
        f = _message(v, f"polyline[{k}]")
        pts.append(
            (
                _double(f[1][0], f"polyline[{k}].x") if 1 in f else 0.0,
                _double(f[2][0], f"polyline[{k}].y") if 2 in f else 0.0,
            )
        )
    return np.array(pts, dtype=np.float64).reshape(-1, 2)


def _message(v, field: str) -> dict[int, list]:
    """A sub-message field (length-delimited), decoded; another wire type raises naming the field."""
    if not isinstance(v, bytes):
        raise ValueError(f"{field}: a varint where a message belongs")
    try:
        return parse_message(v)
    except ValueError as e:
        raise ValueError(f"{field}: {e}") from e


def _double(v, field: str) -> float:
    if not isinstance(v, bytes) or len(v) != 8:
        raise ValueError(f"{field}: not a double")
    return struct.unpack("<d", v)[0]


def _sdc_poses(tracks: list[bytes], sdc, skips: dict[str, int]) -> np.ndarray:
    if not isinstance(sdc, int):
        raise ValueError("sdc_track_index: not a varint")
    if not (0 <= sdc < len(tracks)):
        return np.zeros((0, 3))
    states = _message(tracks[sdc], f"tracks[{sdc}]").get(3, [])
    poses = []
    for k, s in enumerate(states):
        where = f"tracks[{sdc}].states[{k}]"
        f = _message(s, where)
        if not (f.get(11, [0])[0]):
            continue
        x = _double(f[2][0], f"{where}.center_x") if 2 in f else np.nan
        y = _double(f[3][0], f"{where}.center_y") if 3 in f else np.nan
        if 8 in f and not (isinstance(f[8][0], bytes) and len(f[8][0]) == 4):
            raise ValueError(f"{where}.heading: not a float")
        h = struct.unpack("<f", f[8][0])[0] if 8 in f else 0.0
        poses.append((x, y, h))
    p = np.array(poses, dtype=np.float64).reshape(-1, 3)
    ok = np.isfinite(p).all(axis=1)
    if not ok.all():
        _count(skips, "nonfinite_sdc_states", int((~ok).sum()))
    return p[ok]


def decode_scenario(data: bytes, where: str = "") -> GlobalMap:
    """One Scenario message -> GlobalMap (lanes, successors, SDC poses).

    A malformed field raises ValueError naming `where`, the scenario and the element (map_features[k]
    with its id, tracks[k].states[j]) and field.
    """
    sid, ctx = "", "Scenario"
    try:
        sc = parse_message(data)
        if 5 not in sc and 8 not in sc:
            raise ValueError("no scenario_id (field 5) and no map_features (field 8): not a Waymo Scenario")
        ctx = "scenario_id"
        if 5 in sc and not isinstance(sc[5][0], bytes):
            raise ValueError("not a string")
        sid = sc[5][0].decode() if 5 in sc else ""
        skips: dict[str, int] = {}
        ids, centers, succ, pred = [], [], [], []
        for k, mf in enumerate(sc.get(8, [])):
            ctx = f"map_features[{k}]"
            f = _message(mf, ctx)
            if 3 not in f:
                continue
            fid = _ints(f.get(1, [0]))[0]
            ctx = f"map_features[{k}] (id {fid}).lane"
            lane = _message(f[3][0], ctx)
            if lane.get(2, [0])[0] == 3:
                skips["bike_lanes"] = skips.get("bike_lanes", 0) + 1
                continue
            ids.append(fid)
            centers.append(_points(lane.get(8, [])))
            succ.append(_ints(lane.get(10, [])))
            pred.append(_ints(lane.get(9, [])))
        ctx = "tracks"
        sdc = sc.get(6, [-1])[0]
        poses = _sdc_poses(sc.get(2, []), sdc, skips)
    except (ValueError, IndexError, TypeError, AttributeError, struct.error, UnicodeDecodeError) as e:
        scenario = f" (scenario {sid})" if sid else ""
        raise ValueError(f"{where}{scenario}: malformed Scenario protobuf at {ctx} ({e})") from e
    name = sid or where
    if not ids:
        skips["scenarios_without_lanes"] = 1
        log.warning("%s: scenario %s has no lanes", where, sid)
    if len(poses) == 0:
        skips["scenarios_without_sdc_poses"] = 1
    return GlobalMap.build(
        name,
        "waymo",
        ids,
        centers,
        succ,
        predecessors=pred,
        poses=poses if len(poses) else None,
        pose_logs=[name] * len(poses) if len(poses) else None,
        skips=skips,
        where=f"{where} scenario {sid}",
    )


def read_waymo(path: str | Path, check_crc: bool = True) -> Iterator[GlobalMap]:
    """Every Scenario of a Waymo Open Motion TFRecord file as a GlobalMap."""
    for i, rec in enumerate(iter_tfrecord(path, check_crc)):
        yield decode_scenario(rec, where=f"{path}: record {i}")
