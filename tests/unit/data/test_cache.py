"""prepare's work units (cache.py): npz + JSON that round-trip exactly, read without unpickling."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from topogpt.data.maps import cache
from topogpt.data.maps.cache import CacheError, load_map_unit, load_scene_unit, save_map_unit, save_scene_unit
from topogpt.data.maps.sources.base import GlobalMap


def full_map() -> GlobalMap:
    """Every optional field set, lanes of different lengths, a ring."""
    lanes = [np.array([[0.0, 0.0], [1.0, 0.5], [2.0, 0.0]]), np.array([[2.0, 0.0], [5.0, 1e-9]])]
    return GlobalMap(
        name="log_7",
        source="av2",
        lanes=lanes,
        ids=[10, 11],
        edges=[[0, 1]],
        left=[ln + [0, 1.8] for ln in lanes],
        right=[np.zeros((0, 2)), lanes[1] - [0, 1.8]],
        left_marks=["DASHED_WHITE", "unknown"],
        right_marks=["SOLID_YELLOW", "a\nb"],
        is_intersection=np.array([False, True]),
        rings=np.array([False, True]),
        poses=np.array([[0.5, 0.1, 0.2], [3.0, 0.0, -1.0]]),
        pose_logs=["log_7", "log_7"],
        skips={"nonfinite_polylines": 2},
    )


def bare_map() -> GlobalMap:
    """No optional field, no lanes."""
    return GlobalMap(name="empty", source="lanelet2", lanes=[], ids=[], edges=np.zeros((0, 2)))


def assert_same_map(a: GlobalMap, b: GlobalMap) -> None:
    for f in dataclasses.fields(GlobalMap):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, list) and x and isinstance(x[0], np.ndarray):
            assert len(x) == len(y), f.name
            assert all(np.array_equal(p, q) and p.dtype == q.dtype for p, q in zip(x, y, strict=True)), f.name
        elif isinstance(x, np.ndarray):
            assert np.array_equal(x, y) and x.dtype == y.dtype, f.name
        else:
            assert x == y, f.name


def test_every_global_map_field_is_stored():
    assert {f.name for f in dataclasses.fields(GlobalMap)} == {*cache._RAGGED, *cache._ARRAYS, *cache._JSON}


def test_map_unit_round_trip(tmp_path):
    entries = [
        {"map": full_map(), "poses": np.array([[0.5, 0.1, 0.2]]), "summary": {"map": "log_7", "length_m": 5.1}},
        {"map": bare_map(), "poses": np.zeros((0, 3)), "summary": {"map": "empty", "map_skips": {}}},
    ]
    path = tmp_path / "maps" / "a-1234.npz"
    save_map_unit(path, "/data/a.json", entries)
    back = load_map_unit(path)
    assert len(back) == 2
    for e, b in zip(entries, back, strict=True):
        assert_same_map(e["map"], b["map"])
        assert np.array_equal(e["poses"], b["poses"]) and b["summary"] == e["summary"]
    assert [p.name for p in path.parent.iterdir()] == ["a-1234.npz"]  # no temporary file left


def test_scene_unit_round_trip_keeps_field_order_and_types(tmp_path):
    rec = {
        "lanes": np.arange(2 * 20 * 2, dtype=np.float32).reshape(2, 20, 2),
        "edges": np.array([[0, 1]], dtype=np.int64),
        "ids": np.array([4, -4], dtype=np.int64),
        "pose": np.array([1.0, 2.0, 0.5]),
        "source": "lanelet2",
        "map": "m",
        "pose_id": 3,
        "scene_id": "m/000003",
    }
    with_bounds = {**rec, "pose_id": 4, "bound_ids": np.array([4]), "left_marks": "solid\ndashed"}
    empty = {**rec, "lanes": np.zeros((0, 20, 2), np.float32), "edges": np.zeros((0, 2), np.int64)}
    records = [rec, with_bounds, empty]
    save_scene_unit(tmp_path / "u.npz", records)
    back = load_scene_unit(tmp_path / "u.npz")
    for r, b in zip(records, back, strict=True):
        assert list(b) == list(r)
        for k, v in r.items():
            if isinstance(v, np.ndarray):
                assert b[k].dtype == v.dtype and b[k].shape == v.shape and np.array_equal(b[k], v), k
            else:
                assert type(b[k]) is type(v) and b[k] == v, k
    save_scene_unit(tmp_path / "none.npz", [])
    assert load_scene_unit(tmp_path / "none.npz") == []


def test_not_a_unit_is_named(tmp_path):
    junk = tmp_path / "x.npz"
    junk.write_bytes(b"not a zip")
    with pytest.raises(CacheError, match=rf"{junk}: not a readable work unit"):
        load_map_unit(junk)
    save_scene_unit(tmp_path / "s.npz", [])
    with pytest.raises(CacheError, match=r"s.npz: not a map unit of prepare"):
        load_map_unit(tmp_path / "s.npz")
    with pytest.raises(CacheError, match=r"old.pkl: not a work unit \(.npz\)"):
        load_scene_unit(tmp_path / "old.pkl")
