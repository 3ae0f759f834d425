"""Argoverse 2 reader: `log_map_archive_*.json` (the public AV2 map format) plus, where it lies beside the map,
the motion-forecasting scenario `scenario_*.parquet` whose ego track gives the scene poses. No av2 package needed.

Map archive (av2-api `ArgoverseStaticMap.from_json`; keys of `lane_segments` are ignored, `id` counts):

    {"lane_segments": {"<id>": {"id", "is_intersection", "lane_type",
                                "left_lane_boundary": [{"x", "y", "z"}, ...], "left_lane_mark_type",
                                "right_lane_boundary": [...], "right_lane_mark_type",
                                "successors": [ids], "predecessors": [ids],
                                "left_neighbor_id", "right_neighbor_id"}},
     "drivable_areas": {...}, "pedestrian_crossings": {...}}

Centerline = the two boundaries resampled to the same number of points (uniform in arc length, the
larger of the two counts) and averaged, as av2's `compute_midpoint_line` does. Successors and
predecessors both add edges (a link listed on one side only still counts). Coordinates are the city
frame, metres. The map name is the log / scenario id (the part after `log_map_archive_`), so splits go
by log. Only `lane_type` in `lane_types` (default: VEHICLE, BUS) is kept; others are counted as skipped.

Malformed map input. Required per lane segment: `id`, `left_lane_boundary`, `right_lane_boundary`,
`successors`; optional: `predecessors`, `lane_type` (default VEHICLE), `is_intersection` (default
false), the mark types (default 'unknown'), the neighbour ids. A missing required key, a value of the
wrong JSON type (an id that is not an integer, a boundary that is not a list of points with numeric
`x` / `y`, a successor list that is not a list of integer ids, an `is_intersection` that is not a
boolean, ...) or a file that is not UTF-8 JSON raises a ValueError naming the file, the lane segment
and the field. Data holes that the map survives are counted in `GlobalMap.skips` and logged: a
boundary with a NaN / inf point or under 2 points drops its lane (`nonfinite_polylines`,
`short_polylines`, in `GlobalMap.build`; a coordinate too large for a float, 1e400 or an integer of 400 digits,
is inf, the latter logged with its field), a successor / predecessor id that names no lane of the map
(`dangling_successors` / `dangling_predecessors`: archives end at the log's surroundings), a neighbour
id that is not an integer (`bad_neighbor_ids`: the reader does not use neighbours).

Ego poses. An AV2 motion-forecasting scenario is a directory `<id>/` holding `log_map_archive_<id>.json`
and `scenario_<id>.parquet` (one row per track and timestep; av2-api
`scenario_serialization.serialize_argoverse_scenario_parquet`: columns observed, track_id, object_type,
object_category, timestep, position_x, position_y, heading, velocity_x, velocity_y, scenario_id,
start_timestamp, end_timestamp, num_timestamps, focal_track_id, city). Where that parquet is there,
the ego vehicle's track (`track_id == "AV"`) in timestep order, (x, y, heading) in the map's city frame,
all timesteps (observed and future), becomes `GlobalMap.poses` with the scenario id as `pose_logs`, and
scene retrieval subsamples it by travelled distance (scenes.py `subsample_log_poses`), as the paper
retrieves scenes along the ego's path. Without the parquet, the map is read alone and scenes are cut
at poses sampled along the centerlines (the map-only fallback). A parquet that is there but is not a
scenario (not a parquet file, a required column missing or of a non-numeric / non-string type, no AV
track, no finite AV pose, another scenario's `scenario_id`) raises a ValueError naming the file and
the column: falling back to sampled poses would mix pose kinds in a dataset without a word. AV rows
with a null / NaN / inf timestep, position or heading are dropped (`nonfinite_ego_poses`), a repeated
AV timestep keeps its first row (`duplicate_ego_timesteps`); both counted in `GlobalMap.skips`.
"""

from __future__ import annotations

import json
import logging
import math
import re
from pathlib import Path
from typing import Any

import numpy as np

from topogpt.data.maps.sources.base import UNKNOWN_MARK, GlobalMap, _count
from topogpt.data.scene.geometry import resample_polylines

log = logging.getLogger(__name__)

DEFAULT_LANE_TYPES = ("VEHICLE", "BUS")

#: track_id of the ego vehicle in AV2 motion-forecasting scenarios.
EGO_TRACK_ID = "AV"
#: Scenario parquet columns the pose reader needs (the rest of the schema is not read).
POSE_COLUMNS = ("track_id", "timestep", "position_x", "position_y", "heading")

_REQUIRED = ("id", "left_lane_boundary", "right_lane_boundary", "successors")
_INT64 = (-(1 << 63), (1 << 63) - 1)
_INT_STR = re.compile(r"[+-]?\d+")


def _kind(v: Any) -> str:
    return "null" if v is None else type(v).__name__


def _as_id(v: Any, where: str) -> int:
    """An AV2 id: a JSON integer (a decimal string is accepted too); never a bool, float or null."""
    if isinstance(v, str) and _INT_STR.fullmatch(v.strip()):
        v = int(v)
    if isinstance(v, bool) or not isinstance(v, int):
        raise ValueError(f"{where}: must be an integer lane id, got {_kind(v)} {v!r}")
    if not _INT64[0] <= v <= _INT64[1]:
        raise ValueError(f"{where}: lane id {v} does not fit in int64")
    return v


def _id_list(v: Any, where: str) -> list[int]:
    """A list of lane ids (null: none)."""
    if v is None:
        return []
    if not isinstance(v, list):
        raise ValueError(f"{where}: must be a list of lane ids, got {_kind(v)} {v!r}")
    return [_as_id(s, f"{where}[{k}]") for k, s in enumerate(v)]


def _xy(points: Any, where: str) -> np.ndarray:
    """(L, 2) float64 x, y of a boundary: a list of {x, y, z} objects with numeric x and y (z unused)."""
    if not isinstance(points, list):
        raise ValueError(f"{where}: must be a list of {{x, y, z}} points, got {_kind(points)}")
    for k, p in enumerate(points):  # per-point JSON type checks; json.loads already walked every point
        if not isinstance(p, dict):
            raise ValueError(f"{where}[{k}]: a point must be an {{x, y, z}} object, got {_kind(p)}")
        for c in ("x", "y"):
            v = p.get(c, ...)
            if v is ...:
                raise ValueError(f"{where}[{k}]: missing field {c!r}")
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise ValueError(f"{where}[{k}].{c}: must be a number, got {_kind(v)} {v!r}")
    try:
        return np.array([(p["x"], p["y"]) for p in points], dtype=np.float64).reshape(-1, 2)
    except OverflowError:  # an integer beyond float64 (json reads 1e400 as inf, but 1000...0 as an int)
        return _overflowing_xy(points, where)


def _overflowing_xy(points: list[dict], where: str) -> np.ndarray:
    """`_xy` where some x / y is an integer too large for a float: each such value becomes +-inf, logged with its
    field, so the lane is dropped and counted (`nonfinite_polylines`) as one with a 1e400 (inf) point is."""
    out = np.empty((len(points), 2), dtype=np.float64)
    for k, p in enumerate(points):
        for j, c in enumerate(("x", "y")):
            try:
                out[k, j] = float(p[c])
            except OverflowError:
                out[k, j] = math.inf if p[c] > 0 else -math.inf
                log.warning("%s[%d].%s: an integer too large for a float (over 1.8e308); taken as inf", where, k, c)
    return out


def _opt(seg: dict, field: str, types: type | tuple[type, ...], default: Any, where: str) -> Any:
    """An optional field of a lane segment: `default` when missing or null, else it must be of `types`."""
    v = seg.get(field)
    if v is None:
        return default
    if not isinstance(v, types):
        want = types.__name__ if isinstance(types, type) else "/".join(t.__name__ for t in types)
        raise ValueError(f"{where}.{field}: must be {want} or null, got {_kind(v)} {v!r}")
    return v


def midline(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Centerline of a lane from its two boundaries: both resampled to the same count, then averaged."""
    n = max(len(left), len(right), 2)
    res = resample_polylines(np.concatenate([left, right]), np.array([0, len(left), len(left) + len(right)]), n)
    return (res[0] + res[1]) / 2


def _load_segments(path: Path) -> list[tuple[str, Any]]:
    """(key, raw segment) of every lane segment of a map archive; ValueError when the file is no archive."""
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise ValueError(f"{path}: not UTF-8 text (not an AV2 map archive?) ({e})") from e
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from e
    except ValueError as e:  # e.g. an integer of over 4300 digits, which Python refuses to read
        raise ValueError(f"{path}: JSON that cannot be read ({e})") from e
    if not isinstance(data, dict) or "lane_segments" not in data:
        raise ValueError(f"{path}: no 'lane_segments' field (not an AV2 map archive?)")
    segs = data["lane_segments"]
    if isinstance(segs, dict):
        return [(str(k), s) for k, s in segs.items()]
    if isinstance(segs, list):
        return [(str(k), s) for k, s in enumerate(segs)]
    raise ValueError(f"{path}: field 'lane_segments' must be an object (id -> lane segment), got {_kind(segs)}")


def _read_segment(path: Path, key: str, seg: Any, lane_types, skips: dict[str, int]) -> dict | None:
    """One lane segment's fields, validated (see the module docstring); None when its lane type is not kept."""
    if not isinstance(seg, dict):
        raise ValueError(f"{path}: lane_segments[{key}]: must be a lane segment object, got {_kind(seg)}")
    where = f"{path}: lane_segments[{key}]"  # named by its key until its id is known to be good
    for f in _REQUIRED:
        if f not in seg:
            raise ValueError(f"{where}: missing field {f!r}")
    sid = _as_id(seg["id"], f"{where}.id")
    where = f"{path}: lane_segments[{sid}]"
    lane_type = _opt(seg, "lane_type", str, "VEHICLE", where)
    if lane_types is not None and lane_type not in lane_types:
        _count(skips, "other_lane_types")
        return None
    out = {
        "id": sid,
        "left": _xy(seg["left_lane_boundary"], f"{where}.left_lane_boundary"),
        "right": _xy(seg["right_lane_boundary"], f"{where}.right_lane_boundary"),
        "left_mark": _opt(seg, "left_lane_mark_type", str, UNKNOWN_MARK, where) or UNKNOWN_MARK,
        "right_mark": _opt(seg, "right_lane_mark_type", str, UNKNOWN_MARK, where) or UNKNOWN_MARK,
        "successors": _id_list(seg["successors"], f"{where}.successors"),
        "predecessors": _id_list(seg.get("predecessors"), f"{where}.predecessors"),
        "is_intersection": _opt(seg, "is_intersection", bool, False, where),
    }
    for f in ("left_neighbor_id", "right_neighbor_id"):
        v = seg.get(f)
        if v is not None and (isinstance(v, bool) or not isinstance(v, int | str) or not _INT_STR.fullmatch(str(v))):
            _count(skips, "bad_neighbor_ids")
            log.warning("%s.%s: not a lane id (%s %r); ignored (neighbours are not used)", where, f, _kind(v), v)
    left, right = out["left"], out["right"]
    if len(left) < 2 or len(right) < 2:
        out["center"] = np.zeros((min(len(left), len(right), 1), 2))  # counted as a short polyline by build()
    elif not (np.isfinite(left).all() and np.isfinite(right).all()):
        out["center"] = np.full((2, 2), np.nan)  # counted as non-finite by build()
    else:
        out["center"] = midline(left, right)
    return out


def scenario_path(map_path: str | Path) -> Path:
    """The scenario parquet that belongs beside an AV2 map archive: `<dir>/scenario_<id>.parquet`."""
    p = Path(map_path)
    return p.with_name(f"scenario_{p.stem.removeprefix('log_map_archive_')}.parquet")


def read_ego_poses(path: str | Path, scenario_id: str | None = None) -> tuple[np.ndarray, dict[str, int]]:
    """(P, 3) ego poses (x, y, heading) of an AV2 scenario parquet in timestep order, and the counted skips.

    Args:
        path: `scenario_<id>.parquet` (av2-api motion-forecasting schema).
        scenario_id: when given, the file's `scenario_id` column (where it has one) must hold only it.

    Raises:
        ValueError: not a parquet file, a required column (`POSE_COLUMNS`) missing or of the wrong type,
            no AV track, no finite AV pose, another scenario's id; the message names the file and the column.
    """
    try:
        import pyarrow as pa
        import pyarrow.compute as pc
        import pyarrow.parquet as pq
    except ImportError as e:  # pinned in pyproject.toml; only needed where scenarios lie beside the maps
        raise ImportError(f"{path}: reading AV2 scenario parquet needs pyarrow (pip install pyarrow)") from e
    path = Path(path)
    try:
        pf = pq.ParquetFile(path)
        names = set(pf.schema_arrow.names)
        missing = [c for c in POSE_COLUMNS if c not in names]
        if missing:
            raise ValueError(f"{path}: scenario parquet lacks column(s) {missing} (needs {list(POSE_COLUMNS)})")
        cols = [*POSE_COLUMNS, *(["scenario_id"] if "scenario_id" in names else [])]
        table = pf.read(columns=cols)
    except (pa.ArrowException, OSError) as e:
        raise ValueError(f"{path}: not a readable parquet file ({e})") from e

    def text(col: str):
        c = table.column(col)
        if pa.types.is_dictionary(c.type):
            c = c.cast(c.type.value_type)
        if not (pa.types.is_string(c.type) or pa.types.is_large_string(c.type)):
            raise ValueError(f"{path}: column {col!r} must hold strings, has type {c.type}")
        return c

    if "scenario_id" in cols and scenario_id is not None:
        ids = sorted(str(v) for v in pc.unique(text("scenario_id")).to_pylist() if v is not None)
        if ids and ids != [scenario_id]:
            raise ValueError(f"{path}: column 'scenario_id' holds {ids}, the map archive beside it is {scenario_id!r}")
    av = table.filter(pc.equal(text("track_id"), EGO_TRACK_ID))
    if av.num_rows == 0:
        raise ValueError(f"{path}: column 'track_id' has no {EGO_TRACK_ID!r} (ego) track")
    num = {}
    for col in POSE_COLUMNS[1:]:
        c = av.column(col)
        if not (pa.types.is_integer(c.type) or pa.types.is_floating(c.type)):
            raise ValueError(f"{path}: column {col!r} must be numeric, has type {c.type}")
        num[col] = c.cast(pa.float64()).to_numpy()  # nulls become NaN
    rows = np.stack([num[c] for c in POSE_COLUMNS[1:]], axis=1)  # (R, 4) timestep, x, y, heading
    skips: dict[str, int] = {}
    ok = np.isfinite(rows).all(axis=1)
    if not ok.all():
        skips["nonfinite_ego_poses"] = int((~ok).sum())
        log.warning(
            "%s: %d AV row(s) with a null / non-finite timestep, position or heading dropped",
            path,
            skips["nonfinite_ego_poses"],
        )
    rows = rows[ok]
    if len(rows) == 0:
        raise ValueError(f"{path}: the {EGO_TRACK_ID!r} track has no finite position_x / position_y / heading")
    rows = rows[np.argsort(rows[:, 0], kind="stable")]
    first = np.ones(len(rows), bool)
    first[1:] = rows[1:, 0] != rows[:-1, 0]
    if not first.all():
        skips["duplicate_ego_timesteps"] = int((~first).sum())
        log.warning(
            "%s: %d repeated AV timestep(s); the first row of each kept", path, skips["duplicate_ego_timesteps"]
        )
    return np.ascontiguousarray(rows[first, 1:]), skips


def read_av2(
    path: str | Path, *, lane_types: tuple[str, ...] | None = DEFAULT_LANE_TYPES, scenario_poses: bool = True
) -> GlobalMap:
    """Read an AV2 `log_map_archive_*.json` into a GlobalMap (boundaries, mark types, and ego poses).

    Args:
        path: the map archive.
        lane_types: lane types kept (None: all).
        scenario_poses: take the ego poses of `scenario_<id>.parquet` beside the archive where it is there
            (False: never; scenes are then cut at poses sampled along the lanes).

    Raises:
        FileNotFoundError / ValueError: missing file, invalid JSON, no `lane_segments`, a malformed lane
            segment (the message names the file, the lane id and the field), a malformed scenario parquet
            (see `read_ego_poses`).
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"AV2 map not found: {path}")
    name = path.stem.removeprefix("log_map_archive_")
    skips: dict[str, int] = {}
    segs = [s for k, raw in _load_segments(path) if (s := _read_segment(path, k, raw, lane_types, skips)) is not None]
    if not segs:
        raise ValueError(f"{path}: no usable lane segments")
    poses = pose_logs = None
    scenario = scenario_path(path)
    if scenario_poses and scenario.exists():
        poses, pose_skips = read_ego_poses(scenario, scenario_id=name)
        pose_logs = [name] * len(poses)
        skips.update(pose_skips)
    elif scenario_poses:
        log.debug("%s: no %s beside it; poses will be sampled along the lanes", path, scenario.name)

    def col(k: str) -> list:
        return [s[k] for s in segs]

    return GlobalMap.build(
        name,
        "av2",
        col("id"),
        col("center"),
        col("successors"),
        predecessors=col("predecessors"),
        left=col("left"),
        right=col("right"),
        left_marks=col("left_mark"),
        right_marks=col("right_mark"),
        is_intersection=col("is_intersection"),
        poses=poses,
        pose_logs=pose_logs,
        skips=skips,
        where=str(path),
    )
