"""nuPlan map reader: the map GeoPackage (`map.gpkg`), with sqlite3 + shapely only (no geopandas).

A GeoPackage is an SQLite database; each layer is a table whose geometry column (named in
`gpkg_geometry_columns`, usually `geom`) holds a GeoPackage binary blob: the 2-byte magic 'GP', a
version byte, a flags byte (bit 0: byte order, bits 1-3: envelope size code, bit 4: empty), the
int32 srs id, the envelope (0/32/48/48/64 bytes) and then standard WKB, decoded with shapely.

Layers used (nuPlan map schema, UTM metres):
    baseline_paths   geom LineString, lane_fid | lane_connector_fid: the centerline of a lane or connector
    lanes_polygons   fid, lane_fid, left_boundary_fid, right_boundary_fid: the lanes
    lane_connectors  fid, exit_lane_fid (the lane it leaves), entry_lane_fid (the lane it enters)
    boundaries       fid, boundary_type_fid, geom (optional: lane left/right boundaries)

Graph: lane -> connector (connector.exit_lane_fid == lane) and connector -> lane (entry_lane_fid).
Lanes keep their fid as id; connectors get `CONNECTOR_ID_OFFSET + fid` (the two tables number
independently). Connectors are flagged `is_intersection`.

Ego poses: nuPlan log databases (`*.db`, table `ego_pose` with x, y, qw, qx, qy, qz, timestamp) given
as `logs`; then one GlobalMap per log is returned (named by the log file's stem, so splits go by
log), each with that log's poses.
"""

from __future__ import annotations

import logging
import sqlite3
import struct
from pathlib import Path

import numpy as np
import shapely

from topogpt.data.sources.base import UNKNOWN_MARK, GlobalMap

log = logging.getLogger(__name__)

CONNECTOR_ID_OFFSET = 1 << 40
_ENVELOPE_BYTES = {0: 0, 1: 32, 2: 48, 3: 48, 4: 64}


def parse_gpkg_geometry(blob: bytes, where: str = "") -> shapely.Geometry | None:
    """Decode one GeoPackage binary geometry (header + WKB); None for an empty geometry."""
    if blob is None:
        return None
    blob = bytes(blob)
    if len(blob) < 8 or blob[:2] != b"GP":
        raise ValueError(f"{where}: not a GeoPackage geometry blob (magic {blob[:2]!r})")
    flags = blob[3]
    env = (flags >> 1) & 0b111
    if env not in _ENVELOPE_BYTES:
        raise ValueError(f"{where}: bad GeoPackage envelope code {env}")
    if flags & 0b10000:
        return None
    start = 8 + _ENVELOPE_BYTES[env]
    try:
        return shapely.from_wkb(blob[start:])
    except Exception as e:  # shapely.errors.GEOSException and friends
        raise ValueError(f"{where}: bad WKB ({e})") from e


def gpkg_header(srs_id: int = 0) -> bytes:
    """The 8-byte header of a GeoPackage geometry without envelope (little endian), for writers."""
    return b"GP" + bytes([0, 0b1]) + struct.pack("<i", srs_id)


def _tables(db: sqlite3.Connection) -> set[str]:
    return {r[0] for r in db.execute("select name from sqlite_master where type in ('table', 'view')")}


def _geom_column(db: sqlite3.Connection, table: str) -> str:
    try:
        row = db.execute("select column_name from gpkg_geometry_columns where table_name = ?", (table,)).fetchone()
    except sqlite3.DatabaseError:
        row = None
    return row[0] if row else "geom"


def _columns(db: sqlite3.Connection, table: str) -> set[str]:
    return {r[1] for r in db.execute(f'pragma table_info("{table}")')}


def _need(db, path, table, cols, tables):
    if table not in tables:
        raise ValueError(f"{path}: missing layer {table!r} (not a nuPlan map GeoPackage?)")
    missing = set(cols) - _columns(db, table)
    if missing:
        raise ValueError(f"{path}: layer {table!r} lacks column(s) {sorted(missing)}")


def _int(v) -> int | None:
    if v is None or v == "":
        return None
    try:
        return int(float(v))
    except (TypeError, ValueError):
        return None


def _xy(geom, where: str) -> np.ndarray:
    if geom is None:
        return np.zeros((0, 2))
    if geom.geom_type == "MultiLineString":
        geom = shapely.line_merge(geom)
        if geom.geom_type != "LineString":
            raise ValueError(f"{where}: MultiLineString that does not join into one line")
    if geom.geom_type != "LineString":
        raise ValueError(f"{where}: expected a LineString, got {geom.geom_type}")
    return shapely.get_coordinates(geom)[:, :2].astype(np.float64)


def read_ego_poses(db_path: str | Path) -> np.ndarray:
    """(P, 3) ego poses (x, y, yaw) of a nuPlan log database, in time order."""
    db_path = Path(db_path)
    if not db_path.exists():
        raise FileNotFoundError(f"nuPlan log not found: {db_path}")
    with sqlite3.connect(f"file:{db_path}?mode=ro", uri=True) as db:
        if "ego_pose" not in _tables(db):
            raise ValueError(f"{db_path}: missing table 'ego_pose' (not a nuPlan log database?)")
        rows = np.array(db.execute("select x, y, qw, qx, qy, qz from ego_pose order by timestamp").fetchall(), float)
    if rows.size == 0:
        return np.zeros((0, 3))
    x, y, qw, qx, qy, qz = rows.T
    yaw = np.arctan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))
    ok = np.isfinite(rows).all(axis=1)
    return np.stack([x, y, yaw], axis=1)[ok]


def read_nuplan(
    path: str | Path, *, logs: list[str | Path] | None = None, name: str | None = None
) -> GlobalMap | list[GlobalMap]:
    """Read a nuPlan `map.gpkg` into a GlobalMap (or one per log in `logs`, each with its ego poses).

    Raises:
        FileNotFoundError / ValueError: missing file, not an SQLite database, missing layer or column,
            bad geometry (the message names the file, the layer and the row fid).
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"nuPlan map not found: {path}")
    if name is None:  # .../maps/us-nv-las-vegas-strip/9.15.1915/map.gpkg -> us-nv-las-vegas-strip
        name = path.parent.parent.name if path.stem == "map" and path.parent.parent.name else path.stem
    try:
        db = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
        tables = _tables(db)
    except sqlite3.DatabaseError as e:
        raise ValueError(f"{path}: not an SQLite / GeoPackage file ({e})") from e
    skips: dict[str, int] = {}
    try:
        _need(db, path, "baseline_paths", ("fid", "lane_fid", "lane_connector_fid"), tables)
        _need(db, path, "lanes_polygons", ("fid",), tables)
        _need(db, path, "lane_connectors", ("fid", "exit_lane_fid", "entry_lane_fid"), tables)
        gcol = _geom_column(db, "baseline_paths")
        lane_cols = _columns(db, "lanes_polygons")
        lane_key = "lane_fid" if "lane_fid" in lane_cols else "fid"
        lb = "left_boundary_fid" if "left_boundary_fid" in lane_cols else "NULL"
        rb = "right_boundary_fid" if "right_boundary_fid" in lane_cols else "NULL"
        lanes = db.execute(f"select fid, {lane_key}, {lb}, {rb} from lanes_polygons order by fid").fetchall()
        conns = db.execute("select fid, exit_lane_fid, entry_lane_fid from lane_connectors order by fid").fetchall()
        paths = db.execute(
            f'select fid, lane_fid, lane_connector_fid, "{gcol}" from baseline_paths order by fid'
        ).fetchall()
        bounds: dict[int, tuple[np.ndarray, str]] = {}
        if "boundaries" in tables:
            bcol = _geom_column(db, "boundaries")
            has_type = "boundary_type_fid" in _columns(db, "boundaries")
            q = f'select fid, {"boundary_type_fid" if has_type else "NULL"}, "{bcol}" from boundaries'
            for fid, btype, blob in db.execute(q):
                g = parse_gpkg_geometry(blob, f"{path}: boundaries fid {fid}")
                bounds[int(fid)] = (
                    _xy(g, f"{path}: boundaries fid {fid}"),
                    UNKNOWN_MARK if btype is None else str(btype),
                )
    finally:
        db.close()

    center: dict[int, np.ndarray] = {}
    for fid, lane_fid, conn_fid, blob in paths:
        where = f"{path}: baseline_paths fid {fid}"
        lf, cf = _int(lane_fid), _int(conn_fid)
        if lf is None and cf is None:
            skips["baseline_paths_without_owner"] = skips.get("baseline_paths_without_owner", 0) + 1
            continue
        key = lf if lf is not None else CONNECTOR_ID_OFFSET + cf
        center[key] = _xy(parse_gpkg_geometry(blob, where), where)

    ids, centers, succ, lefts, rights, lmarks, rmarks, inter = [], [], [], [], [], [], [], []
    out_of: dict[int, list[int]] = {}
    for fid, exit_fid, entry_fid in conns:
        cid = CONNECTOR_ID_OFFSET + int(fid)
        ex, en = _int(exit_fid), _int(entry_fid)
        if ex is not None:
            out_of.setdefault(ex, []).append(cid)
        ids.append(cid)
        centers.append(center.get(cid, np.zeros((0, 2))))
        succ.append([] if en is None else [en])
        lefts.append(np.zeros((0, 2)))
        rights.append(np.zeros((0, 2)))
        lmarks.append(UNKNOWN_MARK)
        rmarks.append(UNKNOWN_MARK)
        inter.append(True)
    lane_rows = []
    for fid, lane_fid, lbf, rbf in lanes:
        lid = _int(lane_fid)
        lane_rows.append((lid if lid is not None else int(fid), _int(lbf), _int(rbf)))
    no_center = 0
    for lid, lbf, rbf in lane_rows:
        if lid not in center:
            no_center += 1
        ids.append(lid)
        centers.append(center.get(lid, np.zeros((0, 2))))
        succ.append(out_of.get(lid, []))
        lb_, lm = (
            bounds.get(lbf, (np.zeros((0, 2)), UNKNOWN_MARK)) if lbf is not None else (np.zeros((0, 2)), UNKNOWN_MARK)
        )
        rb_, rm = (
            bounds.get(rbf, (np.zeros((0, 2)), UNKNOWN_MARK)) if rbf is not None else (np.zeros((0, 2)), UNKNOWN_MARK)
        )
        lefts.append(lb_)
        rights.append(rb_)
        lmarks.append(lm)
        rmarks.append(rm)
        inter.append(False)
    if no_center:
        skips["lanes_without_baseline_path"] = no_center
    if not ids:
        raise ValueError(f"{path}: no lanes or lane connectors")
    base = GlobalMap.build(
        name,
        "nuplan",
        ids,
        centers,
        succ,
        left=lefts,
        right=rights,
        left_marks=lmarks,
        right_marks=rmarks,
        is_intersection=inter,
        skips=skips,
        where=str(path),
    )
    if not logs:
        return base
    maps = []
    for lg in sorted(map(Path, logs)):
        poses = read_ego_poses(lg)
        maps.append(
            GlobalMap(
                name=lg.stem,
                source="nuplan",
                lanes=base.lanes,
                ids=base.ids,
                edges=base.edges,
                left=base.left,
                right=base.right,
                left_marks=base.left_marks,
                right_marks=base.right_marks,
                is_intersection=base.is_intersection,
                poses=poses,
                pose_logs=[lg.stem] * len(poses),
                skips=dict(base.skips),
            )
        )
    return maps
