"""A prepared AV2 split from scenario fixtures has its scene origins on the ego track (issue 17, item 2).

The fixtures are real AV2 motion-forecasting scenario directories (map archive + scenario parquet, see
tests/unit/data/maps/sources/av2_fixtures.py); `prepare` runs on them as a user runs it, and the shards are read back.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.unit.data.sources.av2_fixtures import EGO_WAYPOINTS, default_tracks, drive, write_av2_scenario
from topogpt.data.batches.dataset import LaneGraphDataset
from topogpt.data.maps.merge import merge_lanes
from topogpt.data.maps.prepare import PrepareConfig, PrepareError, prepare
from topogpt.data.maps.scenes import RetrievalConfig, SceneCutter
from topogpt.data.maps.sources.av2 import read_av2

MIN_DISTANCE = 3.0  # metres of ego travel between two scenes
SHIFT = {"0a1b2c3d-0000": 0.0, "9f8e7d6c-1111": 100.0}  # two scenarios, the second 100 m along x
MAP_ONLY = "5c5c5c5c-2222"  # a third directory, 200 m along x, with its map archive but no scenario parquet


def av2_cfg(root, out, **kw) -> PrepareConfig:
    base = dict(
        source="av2",
        paths=[str(root / "*" / "log_map_archive_*.json")],
        output_dir=str(out),
        splits={"validation": ["9f8e7d6c-*"]},
        scene=RetrievalConfig(pose_spacing=2.0, min_pose_distance=MIN_DISTANCE),
        num_workers=1,
        poses_per_unit=4,  # several scene units per map: pose ids must survive the chunking
        chunk_size=16,
    )
    base.update(kw)
    return PrepareConfig(**base)


def records(out) -> list[dict]:
    return [r for split in ("train", "validation") for r in LaneGraphDataset(out / split, as_graph=False)]


def first_of_each_bucket(track: np.ndarray, d: float) -> list[int]:
    """Indices `subsample_log_poses` promises: the first pose of every `d` metres of travel along the track."""
    kept, travelled, last_bucket = [], 0.0, -1
    for i in range(len(track)):
        if i:
            travelled += float(np.hypot(*(track[i, :2] - track[i - 1, :2])))
        if int(travelled // d) != last_bucket:
            kept.append(i)
            last_bucket = int(travelled // d)
    return kept


def distance_to_polyline(p: np.ndarray, line: np.ndarray) -> float:
    a, b = line[:-1], line[1:]
    ab = b - a
    t = np.clip(((p - a) * ab).sum(1) / np.maximum((ab * ab).sum(1), 1e-12), 0.0, 1.0)
    return float(np.linalg.norm(a + t[:, None] * ab - p, axis=1).min())


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    """One prepare of the three directories (a prepare run spends most of its time starting litdata's workers)."""
    root = tmp_path_factory.mktemp("av2_raw")
    for sid, dx in SHIFT.items():
        write_av2_scenario(root, sid, dx=dx)  # rows shuffled: the reader orders them by timestep
    only_map = write_av2_scenario(root, MAP_ONLY, dx=200.0, parquet=False)
    out = tmp_path_factory.mktemp("av2_out")
    return out, prepare(av2_cfg(root, out)), only_map


def test_scene_origins_lie_on_the_ego_track_spaced_by_travel(prepared):
    out, stats, _ = prepared
    recs = records(out)
    assert {r["map"] for r in recs} == {*SHIFT, MAP_ONLY}
    kept = first_of_each_bucket(drive(EGO_WAYPOINTS), MIN_DISTANCE)
    assert len(kept) >= 7  # ~23 m of travel at 3 m
    for sid, dx in SHIFT.items():
        ego = drive(EGO_WAYPOINTS) + [dx, 0.0, 0.0]  # the AV track written into scenario_<sid>.parquet
        others = [t["states"] for tid, t in default_tracks(dx).items() if tid != "AV"]
        mine = sorted((r for r in recs if r["map"] == sid), key=lambda r: r["pose_id"])
        poses = np.stack([r["pose"] for r in mine])
        for pose in poses:
            assert distance_to_polyline(pose[:2], ego[:, :2]) < 0.01
            assert min(distance_to_polyline(pose[:2], o[:, :2]) for o in others if len(o) > 1) > 0.5
        # each origin is one of the AV's states (position and heading), and they are the ones kept by travel
        match = [int(np.flatnonzero((np.abs(ego - p) < 1e-9).all(axis=1))[0]) for p in poses]
        assert match == kept
        assert [r["pose_id"] for r in mine] == list(range(len(kept)))  # every kept pose made a scene
    assert stats["scenes"] == len(recs)
    summary = {m["map"]: m for m in stats["maps"]}
    assert all(summary[sid]["poses"] == len(kept) and summary[sid]["pose_source"] == "logs" for sid in SHIFT)
    assert {r["map"] for r in LaneGraphDataset(out / "validation", as_graph=False)} == {"9f8e7d6c-1111"}


def test_map_without_scenario_still_prepares_with_sampled_poses(prepared):
    out, stats, only_map = prepared
    mine = sorted((r for r in records(out) if r["map"] == MAP_ONLY), key=lambda r: r["pose_id"])
    sampled = SceneCutter(merge_lanes(read_av2(only_map)), av2_cfg(out, out).scene).poses()  # along lanes, thinned
    assert read_av2(only_map).poses is None
    assert len(mine) == len(sampled) > 0
    np.testing.assert_allclose(np.stack([r["pose"] for r in mine]), sampled)
    ego = drive(EGO_WAYPOINTS) + [200.0, 0.0, 0.0]
    assert max(distance_to_polyline(r["pose"][:2], ego[:, :2]) for r in mine) > 5.0  # lane 13 is not on the AV path
    summary = {m["map"]: m for m in stats["maps"]}
    assert summary[MAP_ONLY]["pose_source"] == "sampled along lanes"


@pytest.mark.parametrize("workers", [1, 2])
@pytest.mark.parametrize("bad", ["successor", "parquet"])
def test_malformed_av2_input_fails_prepare_with_the_file_and_field(tmp_path, workers, bad):
    root = tmp_path / "raw"
    write_av2_scenario(root, "0a1b2c3d-0000")
    p = write_av2_scenario(root, "9f8e7d6c-1111", dx=100.0)
    if bad == "successor":
        data = json.loads(p.read_text())
        data["lane_segments"]["10"]["successors"] = ["abc"]
        p.write_text(json.dumps(data))
        match = r"log_map_archive_9f8e7d6c-1111\.json: lane_segments\[10\]\.successors\[0\]: must be an integer"
    else:
        (p.parent / "scenario_9f8e7d6c-1111.parquet").write_bytes(b"PAR1 but not really")
        match = r"scenario_9f8e7d6c-1111\.parquet: not a readable parquet file"
    with pytest.raises(PrepareError, match=match):  # prepare names the unit and passes the reader's message on
        prepare(av2_cfg(root, tmp_path / "out", num_workers=workers))
