"""Scene records and litdata shards.

One record per scene, a flat dict that litdata serialises field by field:

    lanes   float32 (M, K, 2)   ego-frame centerlines
    edges   int64   (E, 2)      (predecessor, successor) lane indices
    ids     int64   (M,)        source lane ids (merged lanes: the id of their first member)
    pose    float64 (3,)        ego pose (x, y, heading) in the map frame
    source  str                 reader ('lanelet2', 'av2', ...)
    map     str                 map / log name (splits are made by it)
    pose_id int                 index of the pose among the map's poses
    scene_id str                '<map>/<pose_id:06d>', unique in a dataset

With `RetrievalConfig.with_boundaries`, records of sources with boundaries also hold (SceneCutter.boundaries):

    bound_ids             int64   (B,)       distinct map lane ids of the scene
    left_points / right_points    float32 (N, 2)   clipped boundary parts, ego frame
    left_offsets / right_offsets  int64   (P + 1,) part p is points[offsets[p]:offsets[p + 1]]
    left_part / right_part        int64   (P,)     index into bound_ids of each part
    left_marks / right_marks      str              B mark types joined by newlines

`record_to_graph` turns a record back into a LaneGraph; `record_boundaries` gives the boundary parts.
"""

from __future__ import annotations

import fnmatch
import hashlib
import os
import pickle
from pathlib import Path
from typing import Any

import numpy as np

from topogpt.data.maps.cache import load_scene_unit
from topogpt.data.scene.lane_graph import LaneGraph

RECORD_KEYS = ("lanes", "edges", "ids", "pose", "source", "map", "pose_id", "scene_id")


def scene_record(g: LaneGraph, *, pose: np.ndarray, source: str, map_name: str, pose_id: int) -> dict[str, Any]:
    """The shard record of one scene."""
    return {
        "lanes": np.ascontiguousarray(g.lanes, dtype=np.float32),
        "edges": np.ascontiguousarray(g.edges, dtype=np.int64).reshape(-1, 2),
        "ids": np.ascontiguousarray(g.ids if g.ids is not None else np.full(g.num_lanes, -1), dtype=np.int64),
        "pose": np.asarray(pose, dtype=np.float64).reshape(3),
        "source": source,
        "map": map_name,
        "pose_id": int(pose_id),
        "scene_id": f"{map_name}/{int(pose_id):06d}",
    }


def record_to_graph(rec: dict[str, Any], validate: bool = False) -> LaneGraph:
    """LaneGraph of a shard record (named by its scene id); `validate` re-runs LaneGraph's checks."""
    lanes = np.asarray(rec["lanes"], dtype=np.float32)
    edges = np.asarray(rec["edges"], dtype=np.int64).reshape(-1, 2)
    ids = np.asarray(rec["ids"], dtype=np.int64) if "ids" in rec else None
    name = str(rec.get("scene_id", ""))
    if validate:
        return LaneGraph(lanes, edges, ids=ids, name=name)
    return LaneGraph._raw(lanes, edges, None, ids, None, name, {})


def record_boundaries(rec: dict[str, Any], side: str = "left") -> list[tuple[int, str, np.ndarray]]:
    """(lane id, mark type, (n, 2) points) of every boundary part on `side` of a record ([] when absent)."""
    if f"{side}_points" not in rec:
        return []
    pts, off, part = rec[f"{side}_points"], rec[f"{side}_offsets"], rec[f"{side}_part"]
    marks = str(rec.get(f"{side}_marks", "")).split("\n")
    ids = rec["bound_ids"]
    return [
        (int(ids[part[p]]), marks[part[p]] if part[p] < len(marks) else "", pts[off[p] : off[p + 1]])
        for p in range(len(part))
    ]


def atomic_pickle(obj: Any, path: str | Path) -> None:
    """Write a pickle so that the file exists only when complete (tmp + fsync + rename).

    For files other tools read as pickles (the OpenLane-V2 devkit's); prepare's own work units are never pickles
    (cache.py), and nothing here loads one.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        pickle.dump(obj, f, protocol=pickle.HIGHEST_PROTOCOL)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


SHARE_PREFIX = "share:"


def name_share(map_name: str) -> float:
    """A stable number in [0, 1) per map / log name (SHA-1), so a held-out share never moves as data grows."""
    return int.from_bytes(hashlib.sha1(map_name.encode()).digest()[:8], "big") / 2**64


def _matches(map_name: str, pattern: str) -> bool:
    if pattern.startswith(SHARE_PREFIX):
        return name_share(map_name) < _share(pattern)
    return fnmatch.fnmatchcase(map_name, pattern)


def _share(pattern: str) -> float:
    try:
        f = float(pattern[len(SHARE_PREFIX) :])
    except ValueError:
        f = -1.0
    if not 0.0 < f < 1.0:
        raise ValueError(f"splits: pattern {pattern!r} must be 'share:F' with 0 < F < 1 (a share of the names)")
    return f


def split_of(map_name: str, splits: dict[str, list[str]], default: str) -> str:
    """The split of a map / log name: the first split with a matching pattern, else `default`.

    A pattern is an fnmatch pattern of names, or `share:F`: the names whose stable hash (`name_share`) is below F,
    about a share F of all names, the same ones however many other names the dataset holds.
    """
    for split, patterns in splits.items():
        if any(_matches(map_name, pat) for pat in patterns):
            return split
    return default


def assign_splits(names: list[str], splits: dict[str, list[str]], default: str) -> dict[str, str]:
    """The split of every map / log name (`split_of`), with no `share:` split left empty.

    A split with a `share:` pattern that no name falls into (a small dataset: 2 % of 10 logs) gets the one name with
    the lowest hash among those of the default split, while that leaves the default split at least one name.
    """
    names = sorted(set(names))
    out = {n: split_of(n, splits, default) for n in names}
    for split, patterns in splits.items():
        if split == default or not any(p.startswith(SHARE_PREFIX) for p in patterns):
            continue
        if split not in out.values():
            rest = [n for n in names if out[n] == default]
            if len(rest) >= 2:
                out[min(rest, key=name_share)] = split
    return out


def unit_records(item: tuple[str, str, dict[str, str]]):
    """litdata `optimize` fn: yield the records of one finished work unit that belong to one split.

    `item` = (scene unit `.npz` (cache.py), split, map / log name -> split (`assign_splits`)).
    """
    path, split, assignment = item
    for rec in load_scene_unit(path):
        if assignment[rec["map"]] == split:
            yield rec


def write_shards(inputs: list, output_dir: str | Path, chunk_size: int = 64, num_workers: int = 1) -> None:
    """litdata.optimize the records of `inputs` (unit_records items) into `output_dir`.

    Small chunks, because litdata shuffles the chunk order and then within a window of chunks.
    """
    import litdata

    litdata.optimize(
        fn=unit_records,
        inputs=list(inputs),
        output_dir=str(output_dir),
        chunk_size=chunk_size,
        num_workers=max(1, min(num_workers, len(inputs))),
        mode=None,
    )
