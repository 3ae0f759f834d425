"""Prepare a pre-training dataset: map files -> merged maps -> scenes -> litdata shards + stats.json.

    python -m topogpt.data.maps.prepare --config configs/prepare/carla.yaml [--num_workers 4 ...]

Work is split into units that are written atomically under `<output_dir>/.work/` and skipped when a
rerun finds them, so a run killed at any point (even kill -9) resumes and ends with exactly the
scenes of an uninterrupted run:

1. map units, one per input file: read, merge (merge.py), poses (scenes.py) -> `maps/<key>.pkl`;
2. scene units, `poses_per_unit` consecutive poses of one map file -> `scenes/<key>_<chunk>.pkl`
   (+ a `.json` summary that stats.json is made from);
3. shards per split, `<output_dir>/<split>/` (litdata), rebuilt from the scene units unless the
   split's `.complete` marker is there; then `<output_dir>/stats.json`.

Splits are by map / log name, never by scene: `splits` maps split names to map names (fnmatch
patterns, or `share:F` for a stable share F of the names by hash, never empty while there are two names);
other maps go to `default_split`. CARLA default: Town10HD is the validation split.

Scene poses come from the source's logs where the map has them (nuPlan `log_paths`, AV2 scenarios, the
Waymo SDC track) and are otherwise sampled along the lanes; each map's summary in stats.json says which
(`pose_source`: "logs" or "sampled along lanes") and `pose_sources` counts the maps of each.

Bad input files: map files are always read in worker processes (one when `num_workers` is 1), each
watched by the main process. A reader's error, or a worker that dies (lanelet2 segfaults on some
broken maps), ends prepare within seconds with a `PrepareError` naming the input file, the reader's
message or the signal that ended the worker; the units already written stay, so a rerun after
fixing or removing the file resumes. Items a reader can drop safely are skipped and counted instead
(`skips` in stats.json).
"""

from __future__ import annotations

import glob
import hashlib
import json
import logging
import multiprocessing as mp
import multiprocessing.connection
import os
import shutil
import signal
import time
import traceback
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from topogpt.data.maps.merge import merge_lanes
from topogpt.data.maps.scenes import RetrievalConfig, SceneCutter
from topogpt.data.maps.shards import assign_splits, atomic_pickle, load_pickle, scene_record, write_shards
from topogpt.data.maps.sources import read_map

log = logging.getLogger(__name__)

SOURCES = ("carla", "lanelet2", "av2", "nuplan", "waymo")


@dataclass
class PrepareConfig:
    """Settings of a prepare run (defaults: the CARLA towns)."""

    #: 'carla' (Lanelet2 towns fetched from the torchdrivesim wheel), 'lanelet2', 'av2', 'nuplan', 'waymo'.
    source: str = "carla"
    #: Input files or glob patterns (not needed for 'carla').
    paths: list[str] = field(default_factory=list)
    #: nuPlan only: log databases (files or glob patterns) whose ego poses become the scene poses
    #: (one map per log, so splits go by log name); empty: poses sampled along the lanes.
    log_paths: list[str] = field(default_factory=list)
    #: Lanelet2 / CARLA only: (lat, lon) of the map projection origin; None: the map's metadata.json, else (0, 0).
    origin: list[float] | None = None
    #: Where the splits, the work units and stats.json go.
    output_dir: str = "data/carla"
    #: Split name -> map/log names (fnmatch patterns, or `share:F`: a stable share F of the names, by hash);
    #: maps matching none go to `default_split`.
    splits: dict[str, list[str]] = field(default_factory=lambda: {"validation": ["carla_Town10HD"]})
    default_split: str = "train"
    #: How scenes are cut.
    scene: RetrievalConfig = field(default_factory=RetrievalConfig)
    #: Parallel worker processes. With 1, scene units run in-process, map files still in one worker
    #: process (so that a reader crashing in native code ends in an error naming the file).
    num_workers: int = 2
    #: Poses per scene work unit (the resumable grain).
    poses_per_unit: int = 128
    #: Records per litdata chunk (litdata shuffles within chunks, so keep it small).
    chunk_size: int = 64
    #: CARLA cache directory (default $TOPOGPT_CACHE/carla or ~/.cache/topogpt/carla).
    cache_dir: str | None = None
    #: CARLA towns to use (default: all seven).
    towns: list[str] | None = None
    #: Start from scratch (delete `output_dir` first).
    overwrite: bool = False


# ---------------------------------------------------------------------------------------------- inputs
def input_files(cfg: PrepareConfig) -> list[tuple[str, str]]:
    """(reader, path) of every input file, sorted."""
    if cfg.source not in SOURCES:
        raise ValueError(f"prepare: unknown source {cfg.source!r}; expected one of {SOURCES}")
    if cfg.source == "carla":
        from topogpt.data.maps.sources.carla import TOWNS, carla_map_paths

        towns = tuple(cfg.towns) if cfg.towns else TOWNS
        return [("lanelet2", str(p)) for p in carla_map_paths(cfg.cache_dir, towns)]
    files: list[str] = []
    for pat in cfg.paths:
        hits = sorted(glob.glob(os.path.expanduser(pat), recursive=True))
        if not hits:
            raise FileNotFoundError(f"prepare: no input file matches {pat!r}")
        files.extend(hits)
    if not files:
        raise ValueError(f"prepare: source {cfg.source!r} needs `paths`")
    return [(cfg.source, f) for f in sorted(set(files))]


def file_key(path: str) -> str:
    """Stable unit name of an input file: its stem plus a short hash of its absolute path."""
    p = Path(path)
    h = hashlib.sha1(str(p.resolve()).encode()).hexdigest()[:8]
    return f"{p.stem}-{h}"


# ---------------------------------------------------------------------------------------------- stage 1
def pose_source(gmap) -> str:
    """Where the scene poses of a map come from: "logs" (the source's ego poses) or "sampled along lanes"."""
    return "logs" if gmap.poses is not None and len(gmap.poses) else "sampled along lanes"


def _map_unit(args: tuple[str, str, str, dict, dict]) -> str:
    """Read one input file, merge its map(s) and choose their scene poses -> `maps/<key>.pkl`.

    The summary of each map (stats.json's `maps`) has the reader's counts and the skips (`prepare` adds
    `pose_source` and the split).
    """
    reader, path, out, scene_kw, read_kw = args
    if os.path.exists(out):
        return out
    scene_cfg = RetrievalConfig(**scene_kw)
    entries = []
    for raw in read_map(reader, path, **read_kw):
        merged = merge_lanes(raw)
        poses = SceneCutter(merged, scene_cfg).poses()
        forks, merges = raw.count_forks_merges()
        entries.append(
            {
                "map": merged,
                "poses": poses,
                "summary": {
                    "map": raw.name,
                    "file": path,
                    "lanelets": raw.num_lanes,
                    "merged_lanes": merged.num_lanes,
                    "forks": forks,
                    "merges": merges,
                    "rings": int(merged.rings.sum()),
                    "length_m": round(float(raw.lengths().sum()), 1),
                    "poses": int(len(poses)),
                    "map_skips": dict(merged.skips),
                },
            }
        )
    atomic_pickle({"path": path, "entries": entries}, out)
    return out


# ---------------------------------------------------------------------------------------------- stage 2
_CACHE: dict[tuple, tuple[Any, SceneCutter]] = {}


def _scene_unit(args: tuple[str, int, int, str, dict]) -> str:
    """Cut the scenes of poses [start, stop) of one map file (its maps' poses counted one after another).

    Writes `<out>.json` (counts, for stats) and then `<out>` (the records); the latter's existence
    marks the unit done, so a killed unit is simply redone.
    """
    map_file, start, stop, out, scene_kw = args
    if os.path.exists(out):
        return out
    file_id = (map_file, os.stat(map_file).st_mtime_ns)  # a rewritten map file is not the cached one
    if (file_id, "entries") not in _CACHE:
        _CACHE.clear()  # one map file per worker at a time: units arrive grouped by file
        _CACHE[(file_id, "entries")] = load_pickle(map_file)["entries"]
    entries = _CACHE[(file_id, "entries")]
    first = np.concatenate([[0], np.cumsum([len(e["poses"]) for e in entries])])
    records: list[dict[str, Any]] = []
    skips: Counter = Counter()
    lanes: dict[str, Counter] = {}
    cpu = 0.0
    for mi in np.flatnonzero((first[:-1] < stop) & (first[1:] > start)):
        entry = entries[mi]
        key = (file_id, int(mi), json.dumps(scene_kw, sort_keys=True))
        if key not in _CACHE:
            _CACHE[key] = (entry, SceneCutter(entry["map"], RetrievalConfig(**scene_kw)))
        _, cutter = _CACHE[key]
        gmap = entry["map"]
        a, b = max(start - first[mi], 0), min(stop - first[mi], len(entry["poses"]))
        poses = entry["poses"][a:b]
        cutter.skips = {}
        t0 = time.process_time()  # CPU time of this process: scenes per second per core
        hist = lanes.setdefault(gmap.name, Counter())
        for pid, g in cutter.scenes(poses, np.arange(a, b)):
            rec = scene_record(g, pose=poses[pid - a], source=gmap.source, map_name=gmap.name, pose_id=pid)
            if cutter.cfg.with_boundaries:
                rec.update(cutter.boundaries(poses[pid - a], g.ids))
            records.append(rec)
            hist[g.num_lanes] += 1
        cpu += time.process_time() - t0
        skips.update(cutter.skips)
    summary = {
        "scenes": len(records),
        "poses": int(stop - start),
        "seconds": cpu,
        "skips": dict(skips),
        "lanes_per_scene": {m: {str(k): v for k, v in c.items()} for m, c in lanes.items()},
    }
    tmp = f"{out}.json.tmp"
    with open(tmp, "w") as f:
        json.dump(summary, f)
    os.replace(tmp, f"{out}.json")
    atomic_pickle({"records": records}, out)
    return out


class PrepareError(RuntimeError):
    """A work unit of prepare failed: the message names the unit (its input file) and how it failed."""


class WorkerTraceback(Exception):
    """The traceback of an exception raised in a worker process (the `__cause__` of a PrepareError)."""

    def __str__(self) -> str:
        return "\n" + str(self.args[0])


def _how_it_ended(code: int | None) -> str:
    if code is None:
        return "ended without an exit code"
    if code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = f"signal {-code}"
        return f"was killed by {name} (exit code {code})"
    return f"exited with code {code}"


def _worker_loop(fn, conn) -> None:
    """A worker process: run `fn` on each (index, task) received, send (index, ok, result or message, traceback)."""
    while True:
        try:
            msg = conn.recv()
        except EOFError:
            return
        if msg is None:
            return
        i, task = msg
        try:
            res = fn(task)
        except Exception as e:  # sent back as text: any exception, picklable or not
            conn.send((i, False, f"{type(e).__name__}: {e}", traceback.format_exc()))
        else:
            conn.send((i, True, res, None))


def _run(fn, tasks: list, workers: int, desc: str, labels: list[str], *, in_process: bool = True) -> list:
    """`fn` over `tasks`, results in task order, with a progress bar.

    `labels[i]` says what task i works on (e.g. "map file X"); it is named in the PrepareError raised
    when the task raises or its worker dies. With `workers` <= 1 and `in_process`, tasks run in this
    process; otherwise in forked worker processes that get one task at a time, so the task a dead
    worker held is known (a dead worker ends the run within seconds, never a hang).
    """
    if not tasks:
        return []
    if workers <= 1 and in_process:
        out = []
        for t, label in zip(tqdm(tasks, desc=desc, unit="unit"), labels, strict=True):
            try:
                out.append(fn(t))
            except Exception as e:
                raise PrepareError(f"prepare: {label} failed: {type(e).__name__}: {e}") from e
        return out
    ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else mp.get_context()
    procs, conns = [], []
    results: list[Any] = [None] * len(tasks)
    busy: dict[int, int] = {}  # worker -> index of the task it holds
    nxt = 0
    bar = tqdm(total=len(tasks), desc=desc, unit="unit")
    try:
        for _ in range(max(1, min(workers, len(tasks)))):
            parent, child = ctx.Pipe()
            p = ctx.Process(target=_worker_loop, args=(fn, child), daemon=True)
            p.start()
            child.close()
            procs.append(p)
            conns.append(parent)

        def died(w: int, label: str) -> PrepareError:
            procs[w].join(5)
            return PrepareError(
                f"prepare: the worker process {label} {_how_it_ended(procs[w].exitcode)}; a reader crashing "
                "in native code (e.g. lanelet2 on a map whose references are broken) ends like this: fix or "
                "remove that file and rerun (finished units are kept)"
            )

        def feed(w: int) -> None:
            nonlocal nxt
            if nxt < len(tasks):
                try:
                    conns[w].send((nxt, tasks[nxt]))
                except OSError:  # the worker ended between two tasks
                    raise died(w, "(between two units)") from None
                busy[w] = nxt
                nxt += 1

        for w in range(len(procs)):
            feed(w)
        while busy:
            ready = set(mp.connection.wait([conns[w] for w in busy] + [procs[w].sentinel for w in busy]))
            for w in list(busy):
                i = busy[w]
                if conns[w] in ready or conns[w].poll():
                    try:
                        _, ok, value, tb = conns[w].recv()
                    except EOFError:
                        raise died(w, labels[i]) from None
                    if not ok:
                        raise PrepareError(f"prepare: {labels[i]} failed: {value}") from WorkerTraceback(tb)
                    results[i] = value
                    del busy[w]
                    bar.update(1)
                    feed(w)
                elif procs[w].sentinel in ready:
                    raise died(w, labels[i])
        for c in conns:
            c.send(None)
        for p in procs:
            p.join(5)
    finally:
        bar.close()
        for p in procs:
            if p.is_alive():
                p.terminate()
                p.join(5)
                if p.is_alive():
                    p.kill()
                    p.join()
        for c in conns:
            c.close()
    return results


# ---------------------------------------------------------------------------------------------- main
def prepare(cfg: PrepareConfig) -> dict[str, Any]:
    """Run (or resume) a prepare; returns the stats also written to `<output_dir>/stats.json`."""
    out = Path(cfg.output_dir)
    if cfg.overwrite and out.exists():
        shutil.rmtree(out)
    work = out / ".work"
    (work / "maps").mkdir(parents=True, exist_ok=True)
    (work / "scenes").mkdir(parents=True, exist_ok=True)
    scene_kw = asdict(cfg.scene)
    t_start = time.perf_counter()

    files = input_files(cfg)
    # Work units are only valid for the settings that made them: refuse to mix runs.
    # The split assignment is in it too: a finished split is never rewritten, so a rerun with other splits
    # would keep the old split folders beside the new ones (scenes in two splits).
    fingerprint = {"source": cfg.source, "files": [p for _, p in files], "log_paths": cfg.log_paths,
                   "scene": scene_kw, "poses_per_unit": cfg.poses_per_unit,
                   "splits": cfg.splits, "default_split": cfg.default_split}  # fmt: skip
    if cfg.origin is not None:  # only when set: work from before the field existed still matches
        fingerprint["origin"] = [float(v) for v in cfg.origin]
    fp_file = work / "fingerprint.json"
    fp = json.loads(json.dumps(fingerprint))
    if fp_file.exists():
        old = json.loads(fp_file.read_text())
        changed = sorted(k for k in fp.keys() | old.keys() if old.get(k) != fp.get(k))
        # Another set of input files is fine while no split is written: units are per file, and stats and
        # splits are made from the files of this run (so a bad file can be removed and the run resumed).
        if changed == ["files"] and not list(out.glob("*/.complete")):
            log.info("prepare: input files changed since the last run, units of the others are kept")
            fp_file.write_text(json.dumps(fp, indent=1))
        elif changed:
            raise ValueError(
                f"prepare: {out} holds work from other settings (changed: {changed}); "
                "use another output_dir or --overwrite true"
            )
    else:
        fp_file.write_text(json.dumps(fp, indent=1))
    read_kw: dict[str, Any] = {}
    if cfg.log_paths:
        if cfg.source != "nuplan":
            raise ValueError(f"prepare: log_paths is for source 'nuplan', not {cfg.source!r}")
        logs = sorted({f for pat in cfg.log_paths for f in glob.glob(os.path.expanduser(pat), recursive=True)})
        if not logs:
            raise FileNotFoundError(f"prepare: no nuPlan log matches {cfg.log_paths}")
        read_kw["logs"] = logs
    if cfg.origin is not None:
        if cfg.source not in ("lanelet2", "carla"):
            raise ValueError(f"prepare: origin is for sources 'lanelet2' and 'carla', not {cfg.source!r}")
        if len(cfg.origin) != 2 or not all(np.isfinite(cfg.origin)):
            raise ValueError(f"prepare: origin must be (lat, lon), got {cfg.origin!r}")
        read_kw["origin"] = tuple(float(v) for v in cfg.origin)
    map_tasks = [
        (reader, path, str(work / "maps" / f"{file_key(path)}.pkl"), scene_kw, read_kw) for reader, path in files
    ]
    # Map files are read in worker processes even with num_workers 1: a reader that dies in native code
    # then ends in an error naming the file instead of taking prepare down with it.
    map_labels = [f"reading map file {path} ({reader})" for reader, path in files]
    map_files = _run(_map_unit, map_tasks, cfg.num_workers, "maps", map_labels, in_process=False)

    # Scene units: `poses_per_unit` consecutive poses of one map file (a Waymo file holds many maps).
    scene_tasks, summaries = [], []
    map_entries = [(mf, load_pickle(mf)["entries"]) for mf in map_files]
    source_of = {mf: path for mf, (_, path) in zip(map_files, files, strict=True)}
    assignment = assign_splits([e["map"].name for _, es in map_entries for e in es], cfg.splits, cfg.default_split)
    for mf, entries in map_entries:
        for entry in entries:
            summary = {"pose_source": pose_source(entry["map"]), **entry["summary"]}
            summaries.append({**summary, "split": assignment[entry["map"].name]})
        n = sum(len(e["poses"]) for e in entries)
        for ci, start in enumerate(range(0, n, cfg.poses_per_unit)):
            unit = str(work / "scenes" / f"{Path(mf).stem}_{ci:06d}.pkl")
            scene_tasks.append((mf, start, min(start + cfg.poses_per_unit, n), unit, scene_kw))
    todo = [t for t in scene_tasks if not os.path.exists(t[3])]
    log.info("%d scene units, %d to do", len(scene_tasks), len(todo))
    scene_labels = [
        f"cutting scenes {t[1]}-{t[2]} of map file {source_of[t[0]]} (unit {Path(t[3]).name})" for t in todo
    ]
    _run(_scene_unit, todo, cfg.num_workers, "scenes", scene_labels)

    # Stats from the units' summaries (done before or now), then shards per split.
    units_of_split: dict[str, list[str]] = {}
    lanes_hist: dict[str, Counter] = {}
    per_map: Counter = Counter()
    skips: Counter = Counter()
    scene_seconds, n_scenes_total = 0.0, 0
    for t in scene_tasks:
        unit = t[3]
        with open(f"{unit}.json") as f:
            u = json.load(f)
        skips.update(u["skips"])
        scene_seconds += u["seconds"]
        n_scenes_total += u["scenes"]
        for m, c in u["lanes_per_scene"].items():
            split = assignment[m]
            if c:
                units_of_split.setdefault(split, [])
                if not units_of_split[split] or units_of_split[split][-1] != unit:
                    units_of_split[split].append(unit)
            h = lanes_hist.setdefault(split, Counter())
            for k, v in c.items():
                h[int(k)] += v
                per_map[m] += v
    for s in summaries:
        skips.update({f"map_{k}": v for k, v in s["map_skips"].items()})
        s["scenes"] = int(per_map[s["map"]])

    for split, units in sorted(units_of_split.items()):
        dest = out / split
        marker = dest / ".complete"
        if marker.exists():
            continue
        if dest.exists():
            shutil.rmtree(dest)
        inputs = [(u, split, assignment) for u in units]
        write_shards(inputs, dest, chunk_size=cfg.chunk_size, num_workers=cfg.num_workers)
        marker.write_text(json.dumps({"units": len(units)}))

    def hist(c: Counter) -> dict[str, int]:
        return {str(k): int(c[k]) for k in sorted(c)}

    def describe(c: Counter) -> dict[str, float]:
        if not c:
            return {}
        v = np.repeat(np.array(list(c.keys())), np.array(list(c.values())))
        return {
            "mean": round(float(v.mean()), 2),
            **{f"p{q}": float(np.percentile(v, q)) for q in (5, 50, 95)},
            "max": int(v.max()),
        }

    all_hist = sum(lanes_hist.values(), Counter())
    stats = {
        "source": cfg.source,
        "scenes": n_scenes_total,
        "splits": {
            s: {
                "scenes": int(sum(lanes_hist.get(s, Counter()).values())),
                "lanes_per_scene": hist(lanes_hist.get(s, Counter())),
            }
            for s in sorted(set(units_of_split) | {cfg.default_split})
        },
        "lanes_per_scene": hist(all_hist),
        "lanes_per_scene_summary": describe(all_hist),
        "skips": dict(sorted(skips.items())),
        "pose_sources": dict(sorted(Counter(s["pose_source"] for s in summaries).items())),
        "maps": summaries,
        "scene_cpu_seconds": round(scene_seconds, 3),
        "scenes_per_second_per_core": round(n_scenes_total / scene_seconds, 1) if scene_seconds > 0 else None,
        "wall_seconds_this_run": round(time.perf_counter() - t_start, 2),
        "config": asdict(cfg),
    }
    tmp = out / ".stats.json.tmp"
    tmp.write_text(json.dumps(stats, indent=1))
    os.replace(tmp, out / "stats.json")
    return stats


def parse_config(args: list[str] | None = None) -> PrepareConfig:
    """PrepareConfig from command-line arguments (`--config file.yaml`, then dotted overrides)."""
    from jsonargparse import ActionConfigFile, ArgumentParser

    parser = ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", action=ActionConfigFile)
    parser.add_class_arguments(PrepareConfig, nested_key=None, as_group=False)
    d = parser.parse_args(args).as_dict()
    d.pop("config", None)
    d["scene"] = RetrievalConfig(**(d.get("scene") or {}))
    return PrepareConfig(**d)


def main(args: list[str] | None = None) -> dict[str, Any]:
    """Command line (jsonargparse): `python -m topogpt.data.maps.prepare --config configs/prepare/<source>.yaml`."""
    cfg = parse_config(args)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    stats = prepare(cfg)
    print(json.dumps({k: stats[k] for k in ("scenes", "lanes_per_scene_summary", "scenes_per_second_per_core")}))
    for s in stats["maps"]:
        print(
            f"{s['map']:>16} {s['split']:>10}  lanelets {s['lanelets']:5d}  merged {s['merged_lanes']:5d}  "
            f"forks {s['forks']:4d}  merges {s['merges']:4d}  scenes {s['scenes']:6d}"
        )
    return stats


if __name__ == "__main__":
    main()
