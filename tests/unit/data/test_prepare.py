import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from topogpt.data.batches.dataset import LaneGraphDataset
from topogpt.data.maps.prepare import PrepareConfig, parse_config, prepare
from topogpt.data.maps.scenes import RetrievalConfig, validate_scene
from topogpt.data.maps.shards import assign_splits, name_share, record_to_graph, split_of

ROOT = Path(__file__).resolve().parents[3]
TOWNS = ["Town02", "Town01"]


def small_cfg(out, **kw) -> PrepareConfig:
    base = dict(
        source="carla",
        towns=TOWNS,
        output_dir=str(out),
        splits={"validation": ["carla_Town02"]},
        scene=RetrievalConfig(pose_spacing=20.0, min_pose_distance=15.0),
        num_workers=1,
        poses_per_unit=8,
        chunk_size=16,
    )
    base.update(kw)
    return PrepareConfig(**base)


def read_split(d) -> dict[str, dict]:
    return {r["scene_id"]: r for r in LaneGraphDataset(d, as_graph=False)}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref")
    stats = prepare(small_cfg(out))
    return out, stats


def test_prepare_outputs_and_stats(reference):
    out, stats = reference
    train, val = read_split(out / "train"), read_split(out / "validation")
    assert len(train) == stats["splits"]["train"]["scenes"] > 20
    assert len(val) == stats["splits"]["validation"]["scenes"] > 5
    assert {r["map"] for r in train.values()} == {"carla_Town01"}  # split by map, never by scene
    assert {r["map"] for r in val.values()} == {"carla_Town02"}
    on_disk = json.loads((out / "stats.json").read_text())
    assert on_disk["scenes"] == len(train) + len(val)
    assert sum(on_disk["lanes_per_scene"].values()) == on_disk["scenes"]
    hist = on_disk["splits"]["train"]["lanes_per_scene"]
    assert hist == {str(k): v for k, v in sorted(_hist(train).items())}
    maps = {m["map"]: m for m in on_disk["maps"]}
    assert maps["carla_Town01"]["lanelets"] == 124 and maps["carla_Town01"]["merged_lanes"] < 124
    assert maps["carla_Town01"]["scenes"] == len(train)
    assert "cropped_edges" in on_disk["skips"]
    for r in list(train.values())[:50]:
        g = record_to_graph(r, validate=True)
        assert validate_scene(g, (-52, 52), (-32, 32)) is None


def _hist(records):
    c = {}
    for r in records.values():
        c[len(r["lanes"])] = c.get(len(r["lanes"]), 0) + 1
    return c


def test_rerun_is_a_no_op(reference, tmp_path):
    out, stats = reference
    again = prepare(small_cfg(out))
    assert again["scenes"] == stats["scenes"] and again["splits"] == stats["splits"]


def test_split_patterns():
    splits = {"validation": ["carla_Town10HD"], "test": ["log_9*"]}
    assert split_of("carla_Town10HD", splits, "train") == "validation"
    assert split_of("log_942", splits, "train") == "test"
    assert split_of("carla_Town01", splits, "train") == "train"


def test_share_split_holds_out_a_stable_share_of_whole_names():
    names = [f"log_{i:05d}" for i in range(4000)]
    out = assign_splits(names, {"validation": ["share:0.05"]}, "train")
    held = sorted(n for n, s in out.items() if s == "validation")
    assert 0.04 < len(held) / len(names) < 0.06
    # the same names are held out however many others the dataset has (a hash of the name, not of its rank)
    more = assign_splits([*names, *(f"extra_{i}" for i in range(500))], {"validation": ["share:0.05"]}, "train")
    assert all(more[n] == "validation" for n in held) and all(more[n] == "train" for n in names if n not in held)
    # a small dataset still gets one validation name (the lowest hash), and never loses its last training name
    few = assign_splits(["a", "b", "c"], {"validation": ["share:0.02"]}, "train")
    assert sorted(few.values()) == ["train", "train", "validation"]
    assert few[min("abc", key=name_share)] == "validation"
    assert assign_splits(["a"], {"validation": ["share:0.02"]}, "train") == {"a": "train"}
    with pytest.raises(ValueError, match="share:F"):
        split_of("a", {"validation": ["share:1.5"]}, "train")


def test_bad_inputs_named(tmp_path):
    with pytest.raises(ValueError, match="unknown source"):
        prepare(PrepareConfig(source="kitti", output_dir=str(tmp_path)))
    with pytest.raises(FileNotFoundError, match="nothing-here"):
        prepare(PrepareConfig(source="av2", paths=[str(tmp_path / "nothing-here*.json")], output_dir=str(tmp_path)))


@pytest.mark.parametrize("yaml_file", sorted((ROOT / "configs" / "prepare").glob("*.yaml")), ids=lambda p: p.name)
def test_shipped_configs_parse(yaml_file):
    cfg = parse_config(["--config", str(yaml_file)])
    assert cfg.source in ("carla", "lanelet2", "av2", "nuplan", "waymo")
    # Every prepare config cuts at the paper's box. The CPU main job's half box (configs/data/carla_half.yaml) is
    # passed as overrides by CarlaDataModule: test_datamodule.py::test_carla_half_prepares_at_half_the_box.
    assert cfg.scene.k == 20
    assert (cfg.scene.x_range, cfg.scene.y_range) == ((-52.0, 52.0), (-32.0, 32.0))


# `python -m topogpt.data.maps.prepare`, each scene unit followed by a 0.3 s sleep so that the run can be killed midway
# (with num_workers 1 the units run in this process, and `prepare` looks `_scene_unit` up at call time).
SLOW_PREPARE = """
import sys, time
import topogpt.data.maps.prepare as p
unit = p._scene_unit
def slow_unit(args):
    out = unit(args)
    time.sleep(0.3)
    return out
p._scene_unit = slow_unit
p.main(sys.argv[1:])
"""


@pytest.mark.slow
def test_kill_9_then_resume_gives_the_same_scenes(reference, tmp_path):
    ref_out, _ = reference
    out = tmp_path / "killed"
    args = [
        "--source", "carla", "--towns", json.dumps(TOWNS),
        "--output_dir", str(out), "--splits", json.dumps({"validation": ["carla_Town02"]}),
        "--scene.pose_spacing", "20", "--scene.min_pose_distance", "15",
        "--num_workers", "1", "--poses_per_unit", "8", "--chunk_size", "16",
    ]  # fmt: skip
    cmd = [sys.executable, "-m", "topogpt.data.maps.prepare", *args]
    proc = subprocess.Popen(
        [sys.executable, "-c", SLOW_PREPARE, *args], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    units = out / ".work" / "scenes"
    deadline = time.time() + 60
    while time.time() < deadline and len(list(units.glob("*.npz"))) < 3:
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done = len(list(units.glob("*.npz")))
    assert done >= 3 and not (out / "stats.json").exists()  # killed midway
    subprocess.run(cmd, cwd=ROOT, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    for split in ("train", "validation"):
        a, b = read_split(ref_out / split), read_split(out / split)
        assert sorted(a) == sorted(b)
        for k in a:
            np.testing.assert_array_equal(a[k]["lanes"], b[k]["lanes"])
            np.testing.assert_array_equal(a[k]["edges"], b[k]["edges"])


def test_changed_settings_refused(reference):
    out, _ = reference
    cfg = small_cfg(out)
    cfg.scene = RetrievalConfig(pose_spacing=7.0, min_pose_distance=15.0)
    with pytest.raises(ValueError, match=r"other settings \(changed: \['scene'\]\)"):
        prepare(cfg)
    # another split assignment is refused too: the finished split folders would stay as they are
    cfg = small_cfg(out, splits={"validation": ["carla_Town02"], "extra": ["carla_Town01"]})
    with pytest.raises(ValueError, match=r"other settings \(changed: \['splits'\]\)"):
        prepare(cfg)


def test_pose_source_per_map_and_counted(reference):
    _, stats = reference
    assert {m["map"]: m["pose_source"] for m in stats["maps"]} == {
        "carla_Town01": "sampled along lanes",
        "carla_Town02": "sampled along lanes",
    }
    assert stats["pose_sources"] == {"sampled along lanes": 2}


# ------------------------------------------------------------------ origin (Lanelet2 / CARLA projection origin)
def _chain_osm(tmp_path, origin):
    from tests.unit.data.sources.map_fixtures import chain_map, write_lanelet2_osm

    # nodes written in lat/lon around `origin`, no metadata.json: only the config can say where the map is
    return write_lanelet2_osm(tmp_path / "maps" / "chain.osm", chain_map(), origin=origin, metadata=False)


def _l2_cfg(tmp_path, osm, **kw) -> PrepareConfig:
    base = dict(
        source="lanelet2",
        paths=[str(osm)],
        output_dir=str(tmp_path / "out"),
        splits={},
        scene=RetrievalConfig(pose_spacing=10.0, min_pose_distance=10.0),
        num_workers=1,
    )
    return PrepareConfig(**{**base, **kw})


def test_origin_is_passed_to_the_reader(tmp_path, monkeypatch):
    import topogpt.data.maps.prepare as prep

    real = prep.read_map
    calls = tmp_path / "calls.jsonl"

    def recording(source, path, **kw):  # runs in the map worker process: record into a file
        with open(calls, "a") as f:
            f.write(json.dumps({"source": source, **kw}) + "\n")
        return real(source, path, **kw)

    monkeypatch.setattr(prep, "read_map", recording)
    osm = _chain_osm(tmp_path, (49.0, 8.4))
    stats = prepare(_l2_cfg(tmp_path, osm, origin=[49.0, 8.4]))
    assert [json.loads(x) for x in calls.read_text().splitlines()] == [{"source": "lanelet2", "origin": [49.0, 8.4]}]
    maps = list((tmp_path / "out" / ".work" / "maps").glob("*.npz"))
    from topogpt.data.maps.cache import load_map_unit

    (entry,) = load_map_unit(maps[0])
    flat, _ = entry["map"].flat()  # the map's own metres (x 0..30, y within 6 m), as written around that origin
    assert np.abs(flat).max() < 31 and stats["scenes"] > 0
    # without an origin the reader gets no keyword (its default: metadata.json, else (0, 0))
    calls.unlink()
    at_zero = _chain_osm(tmp_path / "zero", (0.0, 0.0))
    prepare(_l2_cfg(tmp_path, at_zero, output_dir=str(tmp_path / "out2")))
    assert json.loads(calls.read_text()) == {"source": "lanelet2"}


def test_origin_only_for_lanelet2_and_carla(tmp_path):
    with pytest.raises(ValueError, match="origin is for sources 'lanelet2' and 'carla', not 'av2'"):
        prepare(PrepareConfig(source="av2", paths=[str(ROOT / "README.md")], output_dir=str(tmp_path), origin=[1, 2]))
    osm = _chain_osm(tmp_path, (0.0, 0.0))
    with pytest.raises(ValueError, match=r"origin must be \(lat, lon\)"):
        prepare(_l2_cfg(tmp_path, osm, origin=[49.0]))


def test_origin_in_the_settings_of_a_run(tmp_path):
    osm = _chain_osm(tmp_path, (49.0, 8.4))
    prepare(_l2_cfg(tmp_path, osm, origin=[49.0, 8.4]))
    with pytest.raises(ValueError, match=r"other settings \(changed: \['origin'\]\)"):
        prepare(_l2_cfg(tmp_path, osm, origin=[49.0, 8.5]))
