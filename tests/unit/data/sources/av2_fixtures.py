"""Writers of small Argoverse 2 fixtures in the real formats: map archives and motion-forecasting scenarios.

A scenario is a directory `<root>/<id>/` with `log_map_archive_<id>.json` (the map) and `scenario_<id>.parquet`
(one row per track and timestep, the columns and types that av2-api's `serialize_argoverse_scenario_parquet`
writes through pandas: observed bool, track_id / object_type string, object_category / timestep int64,
position_x / position_y / heading / velocity_x / velocity_y float64, then the scenario-level scenario_id,
start_timestamp, end_timestamp, num_timestamps, focal_track_id, city repeated on every row).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

#: Timesteps of an AV2 motion-forecasting scenario (11 s at 10 Hz) and how many are observed (5 s).
NUM_TIMESTEPS, NUM_OBSERVED = 110, 50

#: Waypoints of the default ego path of the `fixture_segments` map: along lane 10, then lane 12's turn.
EGO_WAYPOINTS = np.array([[1.0, 0.0], [10.0, 0.0], [16.0, 4.5], [21.0, 8.5]])


# ---------------------------------------------------------------------------------------------- map archive
def pts(xy, z=0.0) -> list[dict]:
    return [{"x": float(x), "y": float(y), "z": z} for x, y in xy]


def segment(i, left, right, succ=(), pred=(), inter=False, lane_type="VEHICLE") -> dict:
    """One lane segment of a map archive (every field the AV2 format has)."""
    return {
        "id": i,
        "is_intersection": inter,
        "lane_type": lane_type,
        "left_lane_boundary": pts(left),
        "left_lane_mark_type": "DASHED_WHITE",
        "right_lane_boundary": pts(right),
        "right_lane_mark_type": "SOLID_YELLOW",
        "successors": list(succ),
        "predecessors": list(pred),
        "right_neighbor_id": None,
        "left_neighbor_id": None,
    }


def write_av2(path: Path, segments: list[dict]) -> Path:
    """Write a `log_map_archive_*.json` with these lane segments (keyed by their id, as AV2 does)."""
    data = {
        "pedestrian_crossings": {},
        "lane_segments": {str(s["id"]): s for s in segments},
        "drivable_areas": {},
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data))
    return path


def fixture_segments() -> list[dict]:
    """10 -> {11, 12}, 11 -> 13 -> 999 (outside the archive), 12 a turn (intersection), 14 a bike lane."""
    a = segment(10, [[0, 1.8], [10, 1.8]], [[0, -1.8], [5, -1.8], [10, -1.8]], succ=[11, 12])
    b = segment(11, [[10, 1.8], [20, 1.8]], [[10, -1.8], [20, -1.8]], pred=[10], succ=[13])
    c = segment(12, [[10, 1.8], [15, 6], [20, 10]], [[10, -1.8], [17, 3], [22, 7]], pred=[10], inter=True)
    d = segment(13, [[20, 1.8], [30, 1.8]], [[20, -1.8], [30, -1.8]], pred=[11], succ=[999])
    bike = segment(14, [[0, 5], [10, 5]], [[0, 4], [10, 4]], lane_type="BIKE")
    return [a, b, c, d, bike]


def shift_segments(segments: list[dict], dx: float = 0.0, dy: float = 0.0) -> list[dict]:
    """The segments moved by (dx, dy) metres (another log at other coordinates)."""
    out = []
    for s in segments:
        s = dict(s)
        for side in ("left_lane_boundary", "right_lane_boundary"):
            s[side] = [{**p, "x": p["x"] + dx, "y": p["y"] + dy} for p in s[side]]
        out.append(s)
    return out


# ---------------------------------------------------------------------------------------------- scenario
def drive(waypoints: np.ndarray, n: int = NUM_TIMESTEPS, power: float = 1.6) -> np.ndarray:
    """(n, 3) x, y, heading of a vehicle driving the waypoint polyline, accelerating (arc length ~ t^power)."""
    seg = np.linalg.norm(np.diff(waypoints, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = cum[-1] * np.linspace(0.0, 1.0, n) ** power
    xy = np.stack([np.interp(s, cum, waypoints[:, 0]), np.interp(s, cum, waypoints[:, 1])], axis=1)
    k = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)  # segment each sample lies on
    d = np.diff(waypoints, axis=0)[k]
    return np.concatenate([xy, np.arctan2(d[:, 1], d[:, 0])[:, None]], axis=1)


def default_tracks(dx: float = 0.0, dy: float = 0.0, ego_waypoints: np.ndarray = EGO_WAYPOINTS) -> dict[str, dict]:
    """track id -> {states (T, 3), object_type, category, timesteps}: the AV (driving `ego_waypoints`), a focal car,
    a pedestrian; all moved by (dx, dy)."""
    off = np.array([dx, dy, 0.0])
    car = drive(np.array([[12.0, 0.0], [29.0, 0.0]]), 80) + off
    return {
        "AV": {"states": drive(np.asarray(ego_waypoints, float)) + off, "object_type": "vehicle", "category": 1},
        "77": {"states": car, "object_type": "vehicle", "category": 3, "timesteps": np.arange(20, 100)},
        "ped-3": {
            "states": np.tile([5.0 + dx, 6.5 + dy, 1.2], (NUM_TIMESTEPS, 1)),
            "object_type": "pedestrian",
            "category": 2,
        },
    }


def scenario_columns(scenario_id: str, tracks: dict[str, dict], city: str = "PIT") -> dict[str, np.ndarray]:
    """The columns of a scenario parquet for these tracks, rows track after track in timestep order."""
    cols: dict[str, list] = {k: [] for k in ("observed", "track_id", "object_type", "object_category", "timestep")}
    for k in ("position_x", "position_y", "heading", "velocity_x", "velocity_y"):
        cols[k] = []
    for tid, t in tracks.items():
        st = np.asarray(t["states"], dtype=np.float64)
        ts = np.asarray(t.get("timesteps", np.arange(len(st))), dtype=np.int64)
        vel = np.gradient(st[:, :2], axis=0) * 10.0 if len(st) > 1 else np.zeros((len(st), 2))  # 10 Hz
        cols["observed"].append(ts < NUM_OBSERVED)
        cols["track_id"].append(np.full(len(st), tid, dtype=object))
        cols["object_type"].append(np.full(len(st), t["object_type"], dtype=object))
        cols["object_category"].append(np.full(len(st), t["category"], dtype=np.int64))
        cols["timestep"].append(ts)
        for k, v in zip(("position_x", "position_y", "heading"), st.T, strict=True):
            cols[k].append(v)
        cols["velocity_x"].append(vel[:, 0])
        cols["velocity_y"].append(vel[:, 1])
    out = {k: np.concatenate(v) for k, v in cols.items()}
    n = len(out["timestep"])
    t0 = 315_967_000_000_000_000
    focal = next((tid for tid, t in tracks.items() if t["category"] == 3), "AV")
    out.update(
        scenario_id=np.full(n, scenario_id, dtype=object),
        start_timestamp=np.full(n, t0, dtype=np.int64),
        end_timestamp=np.full(n, t0 + (NUM_TIMESTEPS - 1) * 100_000_000, dtype=np.int64),
        num_timestamps=np.full(n, NUM_TIMESTEPS, dtype=np.int64),
        focal_track_id=np.full(n, focal, dtype=object),
        city=np.full(n, city, dtype=object),
    )
    return out


def write_scenario_parquet(path: Path, columns: dict, *, shuffle: bool = False, seed: int = 0) -> Path:
    """Write scenario columns as parquet with pyarrow (string columns as arrow strings, the rest as given).

    `shuffle` writes the rows in a random order (the reader must sort by timestep itself).
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    n = len(next(iter(columns.values())))
    order = np.random.default_rng(seed).permutation(n) if shuffle else np.arange(n)
    arrays = {}
    for k, v in columns.items():
        if isinstance(v, pa.Array | pa.ChunkedArray):
            arrays[k] = v.take(pa.array(order))
            continue
        v = np.asarray(v)[order]
        arrays[k] = pa.array(v.tolist(), type=pa.string()) if v.dtype == object else pa.array(v)
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table(arrays), path)
    return path


def write_av2_scenario(
    root: Path,
    scenario_id: str,
    *,
    segments: list[dict] | None = None,
    tracks: dict[str, dict] | None = None,
    dx: float = 0.0,
    dy: float = 0.0,
    shuffle: bool = True,
    parquet: bool = True,
) -> Path:
    """Write `<root>/<id>/log_map_archive_<id>.json` and (with `parquet`) `scenario_<id>.parquet`; the map's path.

    Defaults: the `fixture_segments` map and `default_tracks` (the AV driving along lanes 10 and 12, a focal car on
    lanes 11 / 13, a standing pedestrian); the map and the default tracks are moved by (dx, dy) (given `tracks` are
    written as they are); rows written in a shuffled order.
    """
    d = Path(root) / scenario_id
    segs = shift_segments(fixture_segments() if segments is None else segments, dx, dy)
    map_path = write_av2(d / f"log_map_archive_{scenario_id}.json", segs)
    if parquet:
        cols = scenario_columns(scenario_id, default_tracks(dx, dy) if tracks is None else tracks)
        write_scenario_parquet(d / f"scenario_{scenario_id}.parquet", cols, shuffle=shuffle)
    return map_path


def ego_track(tracks: dict[str, dict]) -> np.ndarray:
    """(T, 3) the AV's states of a tracks dict, in timestep order."""
    return np.asarray(tracks["AV"]["states"], dtype=np.float64)
