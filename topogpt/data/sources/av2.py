"""Argoverse 2 map reader: `log_map_archive_*.json` (the public AV2 map format, no av2 package needed).

    {"lane_segments": {"<id>": {"id", "is_intersection", "lane_type",
                                "left_lane_boundary": [{"x", "y", "z"}, ...], "left_lane_mark_type",
                                "right_lane_boundary": [...], "right_lane_mark_type",
                                "successors": [ids], "predecessors": [ids],
                                "left_neighbor_id", "right_neighbor_id"}},
     "drivable_areas": {...}, "pedestrian_crossings": {...}}

Centerline = the two boundaries resampled to the same number of points (uniform in arc length, the
larger of the two counts) and averaged, as av2's `compute_midpoint_line` does. Successors and
predecessors both add edges (a link listed on one side only still counts). Coordinates are the city
frame, metres. The map name is the log id (the part after `log_map_archive_`), so splits go by log.
Only `lane_type` in `lane_types` (default: VEHICLE, BUS) is kept; others are counted as skipped.

Ego poses: AV2 keeps them in parquet / feather files that need pyarrow; this reader takes none, so
scenes are sampled along the centerlines like Lanelet2 maps (the map archive only covers the log's
surroundings anyway).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from topogpt.data.geometry import resample_polylines
from topogpt.data.sources.base import UNKNOWN_MARK, GlobalMap

log = logging.getLogger(__name__)

DEFAULT_LANE_TYPES = ("VEHICLE", "BUS")


def _xy(points, where: str) -> np.ndarray:
    try:
        return np.array([(float(p["x"]), float(p["y"])) for p in points], dtype=np.float64).reshape(-1, 2)
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{where}: points must be a list of {{x, y, z}} objects ({e!r})") from e


def midline(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Centerline of a lane from its two boundaries: both resampled to the same count, then averaged."""
    n = max(len(left), len(right), 2)
    res = resample_polylines(np.concatenate([left, right]), np.array([0, len(left), len(left) + len(right)]), n)
    return (res[0] + res[1]) / 2


def read_av2(path: str | Path, *, lane_types: tuple[str, ...] | None = DEFAULT_LANE_TYPES) -> GlobalMap:
    """Read an AV2 `log_map_archive_*.json` into a GlobalMap (with boundaries and mark types).

    Raises:
        FileNotFoundError / ValueError: missing file, invalid JSON, no `lane_segments`, a lane segment
            without a required field (the message names the file, the lane id and the field).
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"AV2 map not found: {path}")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from e
    if not isinstance(data, dict) or "lane_segments" not in data:
        raise ValueError(f"{path}: no 'lane_segments' field (not an AV2 map archive?)")
    segs = data["lane_segments"]
    if isinstance(segs, dict):
        segs = list(segs.values())
    name = path.stem.removeprefix("log_map_archive_")
    skips: dict[str, int] = {}
    ids, centers, lefts, rights, lmarks, rmarks, succ, pred, inter = [], [], [], [], [], [], [], [], []
    for seg in segs:
        sid = seg.get("id", "?") if isinstance(seg, dict) else "?"
        where = f"{path}: lane_segments[{sid}]"
        for f in ("id", "left_lane_boundary", "right_lane_boundary", "successors"):
            if not isinstance(seg, dict) or f not in seg:
                raise ValueError(f"{where}: missing field {f!r}")
        if lane_types is not None and seg.get("lane_type", "VEHICLE") not in lane_types:
            skips["other_lane_types"] = skips.get("other_lane_types", 0) + 1
            continue
        left = _xy(seg["left_lane_boundary"], f"{where}.left_lane_boundary")
        right = _xy(seg["right_lane_boundary"], f"{where}.right_lane_boundary")
        if len(left) < 2 or len(right) < 2:
            c = np.zeros((min(len(left), len(right), 1), 2))  # counted as a short polyline by build()
        elif not (np.isfinite(left).all() and np.isfinite(right).all()):
            c = np.full((2, 2), np.nan)  # counted as non-finite by build()
        else:
            c = midline(left, right)
        ids.append(int(seg["id"]))
        centers.append(c)
        lefts.append(left)
        rights.append(right)
        lmarks.append(str(seg.get("left_lane_mark_type") or UNKNOWN_MARK))
        rmarks.append(str(seg.get("right_lane_mark_type") or UNKNOWN_MARK))
        succ.append([int(s) for s in seg.get("successors") or []])
        pred.append([int(s) for s in seg.get("predecessors") or []])
        inter.append(bool(seg.get("is_intersection", False)))
    if not ids:
        raise ValueError(f"{path}: no usable lane segments")
    return GlobalMap.build(
        name,
        "av2",
        ids,
        centers,
        succ,
        predecessors=pred,
        left=lefts,
        right=rights,
        left_marks=lmarks,
        right_marks=rmarks,
        is_intersection=inter,
        skips=skips,
        where=str(path),
    )
