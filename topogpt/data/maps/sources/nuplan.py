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

Bad input: a file that is not an SQLite database, a damaged one (unreadable pages, text that is not
UTF-8), a missing layer or column, an id that is not an integer or a bad geometry blob raises
ValueError naming the file, the layer and, where known, the row fid and column. Items that can be
dropped safely are counted in `skips` (and logged): non-finite boundaries (dropped, the lane kept),
connectors leaving a lane that does not exist, lane boundary / baseline path references to missing
rows, repeated baseline paths of one lane (the first kept), non-finite ego poses (dropped).
"""

from __future__ import annotations

import logging
import sqlite3
import struct
from pathlib import Path

import numpy as np
import shapely

from topogpt.data.maps.sources.base import UNKNOWN_MARK, GlobalMap
from topogpt.data.maps.sources.base import _count as _add_skip

log = logging.getLogger(__name__)

CONNECTOR_ID_OFFSET = 1 << 40
_ENVELOPE_BYTES = {0: 0, 1: 32, 2: 48, 3: 48, 4: 64}


def parse_gpkg_geometry(blob: bytes, where: str = "") -> shapely.Geometry | None:
    """Decode one GeoPackage binary geometry (header + WKB); None for an empty geometry."""
    if blob is None:
        return None
    if not isinstance(blob, bytes | bytearray | memoryview):
        raise ValueError(f"{where}: not a GeoPackage geometry blob (a {type(blob).__name__} value)")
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


_DB_ERRORS = (sqlite3.Error, UnicodeDecodeError)


def _bad_text(db: sqlite3.Connection, table: str | None, max_cells: int = 2_000_000) -> str:
    """' (row fid R, column C: what is wrong)' for the first unreadable cell of `table`; '' when none is found.

    Only called once a query failed: reads the table cell by cell (text as bytes) to find the culprit.
    """
    if table is None:
        return ""
    factory = db.text_factory
    try:
        db.text_factory = bytes
        cols = [r[1].decode(errors="replace") for r in db.execute(f'pragma table_info("{table}")')]
        rowids = [r[0] for r in db.execute(f'select rowid from "{table}" order by rowid')]
        row_name = "row fid" if "fid" in cols else "row"
        for rowid in rowids[: max_cells // max(len(cols), 1)]:
            for col in cols:
                try:
                    q = f'select typeof("{col}"), "{col}" from "{table}" where rowid = ?'
                    row = db.execute(q, (rowid,)).fetchone()
                    if row is None:
                        return f" ({row_name} {rowid}: listed but not found)"
                    if row[0] == b"text" and isinstance(row[1], bytes):
                        row[1].decode()
                except UnicodeDecodeError:
                    return f" ({row_name} {rowid}, column {col!r}: not UTF-8 text)"
                except sqlite3.Error as e:
                    return f" ({row_name} {rowid}, column {col!r}: {e})"
    except Exception:  # a diagnosis only: never hide the error it explains
        pass
    finally:
        db.text_factory = factory
    return ""


def _query(db: sqlite3.Connection, path, what: str, sql: str, params=(), table: str | None = None) -> list:
    """All rows of `sql`; a damaged file raises ValueError naming the file, what was read and the bad row."""
    try:
        return db.execute(sql, params).fetchall()
    except _DB_ERRORS as e:
        raise ValueError(
            f"{path}: {what}: unreadable ({type(e).__name__}: {e}){_bad_text(db, table)}; the file is damaged"
        ) from e


def _tables(db: sqlite3.Connection, path="") -> set[str]:
    try:
        rows = db.execute("select name from sqlite_master where type in ('table', 'view')").fetchall()
    except _DB_ERRORS as e:
        raise ValueError(
            f"{path}: not an SQLite / GeoPackage file, or a damaged one: its table list cannot be read "
            f"({type(e).__name__}: {e}){_bad_text(db, 'sqlite_master')}"
        ) from e
    return {r[0] for r in rows}


def _geom_column(db: sqlite3.Connection, table: str, path="") -> str:
    if "gpkg_geometry_columns" not in _tables(db, path):
        return "geom"
    q = "select column_name from gpkg_geometry_columns where table_name = ?"
    rows = _query(db, path, "layer 'gpkg_geometry_columns'", q, (table,), "gpkg_geometry_columns")
    return rows[0][0] if rows and rows[0][0] else "geom"


def _columns(db: sqlite3.Connection, table: str, path="") -> set[str]:
    return {r[1] for r in _query(db, path, f"columns of layer {table!r}", f'pragma table_info("{table}")')}


def _need(db, path, table, cols, tables):
    if table not in tables:
        raise ValueError(f"{path}: missing layer {table!r} (not a nuPlan map GeoPackage?)")
    missing = set(cols) - _columns(db, table, path)
    if missing:
        raise ValueError(f"{path}: layer {table!r} lacks column(s) {sorted(missing)}")


def _int(v, where: str = "", column: str = "") -> int | None:
    """An id cell (nuPlan stores them as text): None when empty, else an integer; anything else raises."""
    if v is None or v == "":
        return None
    try:
        f = float(v)
        if f.is_integer():
            return int(f)
    except (TypeError, ValueError):
        pass
    raise ValueError(f"{where}: column {column!r}: {v!r} is not an integer id")


def _count(skips: dict[str, int], reason: str, n: int, where: str) -> None:
    """base's count of a skip, logged."""
    _add_skip(skips, reason, n)
    if n:
        log.warning("%s: %d %s (skipped, counted)", where, n, reason.replace("_", " "))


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


def _ego_poses(db_path: Path) -> tuple[np.ndarray, int]:
    """(P, 3) finite ego poses of a log and the number of non-finite ones dropped."""
    if not db_path.exists():
        raise FileNotFoundError(f"nuPlan log not found: {db_path}")
    try:
        db = sqlite3.connect(f"file:{db_path}?mode=ro", uri=True)
    except sqlite3.Error as e:
        raise ValueError(f"{db_path}: cannot open the log database ({e})") from e
    try:
        if "ego_pose" not in _tables(db, db_path):
            raise ValueError(f"{db_path}: missing table 'ego_pose' (not a nuPlan log database?)")
        _need(db, db_path, "ego_pose", ("x", "y", "qw", "qx", "qy", "qz", "timestamp"), {"ego_pose"})
        q = "select x, y, qw, qx, qy, qz from ego_pose order by timestamp"
        rows = _query(db, db_path, "layer 'ego_pose'", q, table="ego_pose")
    finally:
        db.close()
    try:
        rows = np.array([[np.nan if v is None else v for v in r] for r in rows], dtype=np.float64).reshape(-1, 6)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{db_path}: table 'ego_pose': x, y, qw, qx, qy, qz must be numbers ({e})") from e
    if rows.size == 0:
        return np.zeros((0, 3)), 0
    x, y, qw, qx, qy, qz = rows.T
    yaw = np.arctan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))
    ok = np.isfinite(rows).all(axis=1)
    return np.stack([x, y, yaw], axis=1)[ok], int((~ok).sum())


def read_ego_poses(db_path: str | Path) -> np.ndarray:
    """(P, 3) ego poses (x, y, yaw) of a nuPlan log database, in time order (non-finite ones dropped, logged)."""
    db_path = Path(db_path)
    poses, bad = _ego_poses(db_path)
    if bad:
        log.warning("%s: %d non-finite ego pose(s) dropped", db_path, bad)
    return poses


def read_nuplan(
    path: str | Path, *, logs: list[str | Path] | None = None, name: str | None = None
) -> GlobalMap | list[GlobalMap]:
    """Read a nuPlan `map.gpkg` into a GlobalMap (or one per log in `logs`, each with its ego poses).

    Raises:
        FileNotFoundError / ValueError: missing file, not an SQLite database, a damaged one, missing
            layer or column, an id that is not an integer, bad geometry (the message names the file,
            the layer and, where known, the row fid and column).
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"nuPlan map not found: {path}")
    if name is None:  # .../maps/us-nv-las-vegas-strip/9.15.1915/map.gpkg -> us-nv-las-vegas-strip
        name = path.parent.parent.name if path.stem == "map" and path.parent.parent.name else path.stem
    lanes, conns, paths, brows = _read_layers(path)
    skips: dict[str, int] = {}
    bounds = _boundaries(path, brows, skips)
    center = _baseline_paths(path, paths, skips)
    cols = _lane_columns(path, lanes, conns, center, bounds, bool(brows), skips)
    base = GlobalMap.from_columns(name, "nuplan", cols, skips, str(path))
    if not logs:
        return base
    return _per_log(base, logs)


def _read_layers(path: Path) -> tuple[list, list, list, list]:
    """The rows of the layers read (lanes_polygons, lane_connectors, baseline_paths, boundaries), checked."""
    try:
        db = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    except sqlite3.Error as e:
        raise ValueError(f"{path}: not an SQLite / GeoPackage file ({e})") from e
    try:
        tables = _tables(db, path)
        _need(db, path, "baseline_paths", ("fid", "lane_fid", "lane_connector_fid"), tables)
        _need(db, path, "lanes_polygons", ("fid",), tables)
        _need(db, path, "lane_connectors", ("fid", "exit_lane_fid", "entry_lane_fid"), tables)
        gcol = _geom_column(db, "baseline_paths", path)
        _need(db, path, "baseline_paths", (gcol,), tables)
        lane_cols = _columns(db, "lanes_polygons", path)
        lane_key = "lane_fid" if "lane_fid" in lane_cols else "fid"
        lb = "left_boundary_fid" if "left_boundary_fid" in lane_cols else "NULL"
        rb = "right_boundary_fid" if "right_boundary_fid" in lane_cols else "NULL"
        q = f"select fid, {lane_key}, {lb}, {rb} from lanes_polygons order by fid"
        lanes = _query(db, path, "layer 'lanes_polygons'", q, table="lanes_polygons")
        q = "select fid, exit_lane_fid, entry_lane_fid from lane_connectors order by fid"
        conns = _query(db, path, "layer 'lane_connectors'", q, table="lane_connectors")
        q = f'select fid, lane_fid, lane_connector_fid, "{gcol}" from baseline_paths order by fid'
        paths = _query(db, path, "layer 'baseline_paths'", q, table="baseline_paths")
        brows = []
        if "boundaries" in tables:
            bcol = _geom_column(db, "boundaries", path)
            _need(db, path, "boundaries", ("fid", bcol), tables)
            has_type = "boundary_type_fid" in _columns(db, "boundaries", path)
            q = f'select fid, {"boundary_type_fid" if has_type else "NULL"}, "{bcol}" from boundaries order by fid'
            brows = _query(db, path, "layer 'boundaries'", q, table="boundaries")
    finally:
        db.close()
    return lanes, conns, paths, brows


def _boundaries(path: Path, brows: list, skips: dict[str, int]) -> dict[int, tuple[np.ndarray, str]]:
    """Boundary fid -> ((L, 2) points, mark type); a non-finite boundary becomes empty (counted)."""
    bounds: dict[int, tuple[np.ndarray, str]] = {}
    nonfinite_bounds = 0
    for fid, btype, blob in brows:
        where = f"{path}: boundaries fid {fid}"
        xy = _xy(parse_gpkg_geometry(blob, where), where)
        if not np.isfinite(xy).all():
            nonfinite_bounds += 1
            xy = np.zeros((0, 2))
        bounds[_int(fid, where, "fid")] = (xy, UNKNOWN_MARK if btype is None else str(btype))
    _count(skips, "nonfinite_boundaries", nonfinite_bounds, str(path))
    return bounds


def _baseline_paths(path: Path, paths: list, skips: dict[str, int]) -> dict[int, np.ndarray]:
    """Lane id (connectors: CONNECTOR_ID_OFFSET + fid) -> (K, 2) centerline; the first of repeated ones kept."""
    center: dict[int, np.ndarray] = {}
    duplicate_paths = 0
    for fid, lane_fid, conn_fid, blob in paths:
        where = f"{path}: baseline_paths fid {fid}"
        lf, cf = _int(lane_fid, where, "lane_fid"), _int(conn_fid, where, "lane_connector_fid")
        if lf is None and cf is None:
            skips["baseline_paths_without_owner"] = skips.get("baseline_paths_without_owner", 0) + 1
            continue
        key = lf if lf is not None else CONNECTOR_ID_OFFSET + cf
        xy = _xy(parse_gpkg_geometry(blob, where), where)
        if key in center:
            duplicate_paths += 1
            continue
        center[key] = xy
    _count(skips, "duplicate_baseline_paths", duplicate_paths, str(path))
    return center


def _lane_columns(path: Path, lanes: list, conns: list, center: dict, bounds: dict, has_bounds: bool, skips) -> dict:
    """Connectors, then lanes, as the lists `GlobalMap.build` takes (ids, centers, succ, lefts, ...); counted."""
    ids, centers, succ, lefts, rights, lmarks, rmarks, inter = [], [], [], [], [], [], [], []
    lane_rows = []
    for fid, lane_fid, lbf, rbf in lanes:
        where = f"{path}: lanes_polygons fid {fid}"
        lid = _int(lane_fid, where, "lane_fid")
        lane_rows.append(
            (
                lid if lid is not None else _int(fid, where, "fid"),
                _int(lbf, where, "left_boundary_fid"),
                _int(rbf, where, "right_boundary_fid"),
            )
        )
    lane_ids = {lid for lid, _, _ in lane_rows}
    out_of: dict[int, list[int]] = {}
    from_missing = 0
    for fid, exit_fid, entry_fid in conns:
        where = f"{path}: lane_connectors fid {fid}"
        cid = CONNECTOR_ID_OFFSET + _int(fid, where, "fid")
        ex, en = _int(exit_fid, where, "exit_lane_fid"), _int(entry_fid, where, "entry_lane_fid")
        if ex is not None:
            out_of.setdefault(ex, []).append(cid)
            from_missing += ex not in lane_ids
        ids.append(cid)
        centers.append(center.get(cid, np.zeros((0, 2))))
        succ.append([] if en is None else [en])
        lefts.append(np.zeros((0, 2)))
        rights.append(np.zeros((0, 2)))
        lmarks.append(UNKNOWN_MARK)
        rmarks.append(UNKNOWN_MARK)
        inter.append(True)
    _count(skips, "connectors_from_missing_lanes", from_missing, str(path))
    no_center = missing_bounds = 0
    none = (np.zeros((0, 2)), UNKNOWN_MARK)
    for lid, lbf, rbf in lane_rows:
        if lid not in center:
            no_center += 1
        ids.append(lid)
        centers.append(center.get(lid, np.zeros((0, 2))))
        succ.append(out_of.get(lid, []))
        if has_bounds:
            missing_bounds += sum(b is not None and b not in bounds for b in (lbf, rbf))
        lb_, lm = bounds.get(lbf, none) if lbf is not None else none
        rb_, rm = bounds.get(rbf, none) if rbf is not None else none
        lefts.append(lb_)
        rights.append(rb_)
        lmarks.append(lm)
        rmarks.append(rm)
        inter.append(False)
    _count(skips, "missing_boundaries", missing_bounds, str(path))
    known = lane_ids | {i for i in ids if i >= CONNECTOR_ID_OFFSET}
    _count(skips, "baseline_paths_of_missing_lanes", sum(k not in known for k in center), str(path))
    if no_center:
        skips["lanes_without_baseline_path"] = no_center
    if not ids:
        raise ValueError(f"{path}: no lanes or lane connectors")
    return {"ids": ids, "centers": centers, "succ": succ, "lefts": lefts, "rights": rights,
            "lmarks": lmarks, "rmarks": rmarks, "inter": inter}  # fmt: skip


def _per_log(base: GlobalMap, logs: list[str | Path]) -> list[GlobalMap]:
    """One GlobalMap per log database: the map of `base` with that log's ego poses (named by the log)."""
    maps = []
    for lg in sorted(map(Path, logs)):
        poses, bad = _ego_poses(lg)
        log_skips = dict(base.skips)
        _count(log_skips, "nonfinite_ego_poses", bad, str(lg))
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
                skips=log_skips,
            )
        )
    return maps
