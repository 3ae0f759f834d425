"""Bad map files through `prepare`, with one and with two workers (issue 17, item 4).

Each bad file sits beside a good one; prepare must end in a PrepareError naming the bad file and what is
wrong with it (a reader's message, or the signal that ended a worker) and must never hang: every test runs
under a 60 s alarm that turns a hang into a failure (the tests assert no time). Bad files are made by writing a
valid fixture in its real format and damaging it.
"""

from __future__ import annotations

import json
import os
import re
import signal
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

import topogpt.data.maps.prepare as prep
from tests.unit.data.sources.av2_fixtures import fixture_segments, write_av2
from tests.unit.data.sources.map_fixtures import chain_map, write_lanelet2_osm
from tests.unit.data.sources.test_nuplan import write_gpkg
from tests.unit.data.sources.test_waymo import fixture_scenario, tfrecord
from topogpt.data.maps.prepare import PrepareConfig, PrepareError, prepare
from topogpt.data.maps.scenes import RetrievalConfig

ROOT = Path(__file__).resolve().parents[3]


@pytest.fixture(autouse=True)
def no_hang():
    """A prepare that hangs (the old Pool.imap did when a worker died) fails the test after 60 s."""

    def hung(signum, frame):
        raise TimeoutError("prepare hung (no result after 60 s)")

    old = signal.signal(signal.SIGALRM, hung)
    signal.alarm(60)
    yield
    signal.alarm(0)
    signal.signal(signal.SIGALRM, old)


def cfg(source, paths, out, workers, **kw) -> PrepareConfig:
    return PrepareConfig(
        source=source,
        paths=[str(p) for p in paths],
        output_dir=str(out),
        splits={},
        scene=RetrievalConfig(pose_spacing=10.0, min_pose_distance=10.0),
        num_workers=workers,
        poses_per_unit=4,
        **kw,
    )


# ------------------------------------------------------------------ bad inputs: (source, good file, bad file, detail)
def lanelet2_missing_way(d: Path):
    good = write_lanelet2_osm(d / "a" / "a_good.osm", chain_map())
    bad = write_lanelet2_osm(d / "b" / "b_bad.osm", chain_map())
    text = bad.read_text()
    wid = re.search(r'<relation id="1"[^>]*><member type="way" ref="(\d+)"', text).group(1)
    bad.write_text(
        text.replace(f'<member type="way" ref="{wid}" role="left"/>', '<member type="way" ref="999999" role="left"/>')
    )
    return "lanelet2", good, bad, r"lanelet 1: member 'left' points at missing way 999999"


def lanelet2_missing_node(d: Path):
    good = write_lanelet2_osm(d / "a" / "a_good.osm", chain_map())
    bad = write_lanelet2_osm(d / "b" / "b_bad.osm", chain_map())
    text = bad.read_text()
    bad.write_text(re.sub(r'<nd ref="\d+"/>', '<nd ref="888888"/>', text, count=1))
    return "lanelet2", good, bad, r"way \d+ .*points at missing node 888888"


def _av2(d: Path, edit):
    good = write_av2(d / "log_map_archive_a0.json", fixture_segments())
    bad = write_av2(d / "log_map_archive_b1.json", fixture_segments())
    data = json.loads(bad.read_text())
    edit(data)
    bad.write_text(json.dumps(data))
    return good, bad


def av2_successor_not_an_id(d: Path):
    good, bad = _av2(d, lambda x: x["lane_segments"]["10"].__setitem__("successors", ["abc"]))
    return "av2", good, bad, r"lane_segments\[10\]\.successors\[0\]: must be an integer lane id, got str 'abc'"


def av2_id_not_an_id(d: Path):
    good, bad = _av2(d, lambda x: x["lane_segments"]["10"].__setitem__("id", "x1"))
    return "av2", good, bad, r"lane_segments\[10\]\.id: must be an integer lane id, got str 'x1'"


def av2_lane_segments_null(d: Path):
    good, bad = _av2(d, lambda x: x.__setitem__("lane_segments", None))
    return "av2", good, bad, r"field 'lane_segments' must be an object .*got null"


def nuplan_corrupted_bytes(d: Path):
    """Bytes of a text cell overwritten in the file: the UnicodeDecodeError of issue 17."""
    good = write_gpkg(d / "a_good.gpkg")
    bad = write_gpkg(d / "b_bad.gpkg")
    db = sqlite3.connect(bad)
    db.execute("update lanes_polygons set left_boundary_fid = 'MARKER-MARKER' where fid = 52")
    db.commit()
    db.close()
    raw = bad.read_bytes()
    bad.write_bytes(raw.replace(b"MARKER-MARKER", b"\xff\xfe" * 6 + b"\xff"))
    return (
        "nuplan",
        good,
        bad,
        r"layer 'lanes_polygons': unreadable .*row fid 52, column 'left_boundary_fid': not UTF-8",
    )


def waymo_empty_tfrecord(d: Path):
    good = d / "a_good.tfrecord"
    good.write_bytes(tfrecord([fixture_scenario("scn-a")]))
    bad = d / "b_bad.tfrecord"
    bad.write_bytes(b"")
    return "waymo", good, bad, r"empty file \(0 bytes\)"


BAD_INPUTS = [
    lanelet2_missing_way,
    lanelet2_missing_node,
    av2_successor_not_an_id,
    av2_id_not_an_id,
    av2_lane_segments_null,
    nuplan_corrupted_bytes,
    waymo_empty_tfrecord,
]


@pytest.mark.parametrize("workers", [1, 2])
@pytest.mark.parametrize("make", BAD_INPUTS, ids=lambda f: f.__name__)
def test_bad_map_file_ends_in_an_error_naming_it(tmp_path, make, workers):
    (tmp_path / "in").mkdir()
    source, good, bad, detail = make(tmp_path / "in")
    with pytest.raises(PrepareError) as e:
        prepare(cfg(source, [good, bad], tmp_path / "out", workers))
    msg = str(e.value)
    assert f"reading map file {bad} ({source}) failed" in msg, msg
    assert re.search(detail, msg), msg
    assert str(good) not in msg
    assert not (tmp_path / "out" / "stats.json").exists()


def test_a_run_resumes_once_the_bad_file_is_removed(tmp_path):
    source, good, bad, _ = lanelet2_missing_way(tmp_path / "in")
    out = tmp_path / "out"
    with pytest.raises(PrepareError, match="b_bad.osm"):
        prepare(cfg(source, [good, bad], out, 1))
    (unit,) = (out / ".work" / "maps").glob("a_good-*.npz")  # the good file was done before the bad one
    before = unit.stat().st_mtime_ns
    stats = prepare(cfg(source, [good], out, 1))
    assert unit.stat().st_mtime_ns == before  # kept, not redone
    assert [m["map"] for m in stats["maps"]] == ["a_good"] and stats["scenes"] > 0


# ------------------------------------------------------------------ workers that die or raise
def _dying_map_unit(how: str):
    real = prep._map_unit

    def unit(args):
        if "b_bad" in args[1]:
            if how == "segv":
                os.kill(os.getpid(), signal.SIGSEGV)
            elif how == "exit":
                os._exit(3)
            raise RuntimeError("boom in the reader")
        return real(args)

    return unit


@pytest.mark.parametrize("workers", [1, 2])
@pytest.mark.parametrize(
    ("how", "detail"),
    [
        (
            "segv",
            r"the worker process reading map file \S*b_bad.osm \(lanelet2\) was killed by SIGSEGV \(exit code -11\)",
        ),
        ("exit", r"the worker process reading map file \S*b_bad.osm \(lanelet2\) exited with code 3"),
        ("raise", r"reading map file \S*b_bad.osm \(lanelet2\) failed: RuntimeError: boom in the reader"),
    ],
    ids=["segv", "exit", "raise"],
)
def test_map_worker_that_dies_or_raises(tmp_path, monkeypatch, workers, how, detail):
    files = [write_lanelet2_osm(tmp_path / n / f"{n}.osm", chain_map()) for n in ("a_good", "b_bad", "c_good")]
    monkeypatch.setattr(prep, "_map_unit", _dying_map_unit(how))  # forked workers inherit it
    with pytest.raises(PrepareError, match=detail) as e:
        prepare(cfg("lanelet2", files, tmp_path / "out", workers))
    if how == "raise":  # the worker's own traceback travels with the error
        assert "boom in the reader" in str(e.value.__cause__) and "_map_unit" not in str(e.value)


def test_real_lanelet2_segfault_is_caught(tmp_path, monkeypatch):
    """Without the reader's reference check lanelet2 itself segfaults on the map (RoutingGraph): the worker's death
    names the file instead of hanging prepare (two workers) or killing it (one)."""
    import topogpt.data.maps.sources.lanelet2 as l2

    monkeypatch.setattr(l2, "check_references", lambda *a, **k: None)
    _, good, bad, _ = lanelet2_missing_way(tmp_path / "in")
    for workers in (1, 2):
        with pytest.raises(PrepareError, match=rf"reading map file {re.escape(str(bad))} \(lanelet2\)"):
            prepare(cfg("lanelet2", [good, bad], tmp_path / f"out{workers}", workers))


@pytest.mark.parametrize("workers", [1, 2])
def test_scene_unit_that_raises_names_its_file(tmp_path, monkeypatch, workers):
    files = [write_lanelet2_osm(tmp_path / n / f"{n}.osm", chain_map()) for n in ("a_good", "b_bad")]
    real = prep._scene_unit

    def unit(args):
        if "b_bad" in Path(args[0]).name:
            raise ValueError("no scenes here")
        return real(args)

    monkeypatch.setattr(prep, "_scene_unit", unit)
    match = rf"cutting scenes 0-\d+ of map file {re.escape(str(files[1]))} .*failed: ValueError: no scenes here"
    with pytest.raises(PrepareError, match=match):
        prepare(cfg("lanelet2", files, tmp_path / "out", workers))


def test_scene_worker_that_dies(tmp_path, monkeypatch):
    files = [write_lanelet2_osm(tmp_path / n / f"{n}.osm", chain_map()) for n in ("a_good", "b_bad")]
    real = prep._scene_unit

    def unit(args):
        if "b_bad" in Path(args[0]).name:
            os.kill(os.getpid(), signal.SIGKILL)
        return real(args)

    monkeypatch.setattr(prep, "_scene_unit", unit)
    with pytest.raises(PrepareError, match=r"the worker process cutting scenes .*b_bad.osm .*killed by SIGKILL"):
        prepare(cfg("lanelet2", files, tmp_path / "out", 2))


# `python -m topogpt.data.maps.prepare` as a user runs it, with one map unit that segfaults in its worker.
DYING_PREPARE = """
import os, signal, sys
import topogpt.data.maps.prepare as p
real = p._map_unit
def unit(args):
    if "b_bad" in args[1]:
        os.kill(os.getpid(), signal.SIGSEGV)
    return real(args)
p._map_unit = unit
p.main(sys.argv[1:])
"""


def test_command_line_fails_fast_with_the_file(tmp_path):
    files = [write_lanelet2_osm(tmp_path / n / f"{n}.osm", chain_map()) for n in ("a_good", "b_bad")]
    args = ["--source", "lanelet2", "--paths", json.dumps([str(f) for f in files]), "--splits", "{}"]
    args += ["--output_dir", str(tmp_path / "out"), "--num_workers", "2"]
    r = subprocess.run(
        [sys.executable, "-c", DYING_PREPARE, *args], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 1
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("topogpt.data.maps.prepare.PrepareError: prepare: the worker process reading map file")
    assert f"{files[1]} (lanelet2) was killed by SIGSEGV" in last


def test_a_script_without_a_main_guard_gets_an_error_not_empty_splits(tmp_path):
    """litdata's shard workers start by importing the calling script; without `if __name__ == '__main__':` they
    rerun it instead of writing, and the split used to read as prepared with no records in it."""
    osm = write_lanelet2_osm(tmp_path / "a" / "a.osm", chain_map())
    out = tmp_path / "out"
    script = tmp_path / "unguarded.py"
    script.write_text(
        "from topogpt.data.maps.prepare import main\n"
        f"main(['--source', 'lanelet2', '--paths', '[\"{osm}\"]', '--output_dir', '{out}', '--splits', '{{}}',"
        " '--num_workers', '1', '--scene.pose_spacing', '10', '--scene.min_pose_distance', '10'])\n"
    )
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, cwd=ROOT, timeout=55)
    assert proc.returncode != 0
    err = proc.stderr
    assert "litdata wrote no records" in err and "if __name__ == '__main__':" in err, err[-2000:]
    assert not (out / "train" / ".complete").exists()
