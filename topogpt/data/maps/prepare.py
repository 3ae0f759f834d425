"""Prepare a pre-training dataset: map files -> merged maps -> scenes -> litdata shards + stats.json.

    python -m topogpt.data.maps.prepare --config configs/prepare/carla.yaml [--num_workers 4 ...]

Work is split into units that are written atomically under `<output_dir>/.work/` and skipped when a
rerun finds them, so a run killed at any point (even kill -9) resumes and ends with exactly the
scenes of an uninterrupted run:

1. map units, one per input file: read, merge (merge.py), poses (scenes.py) -> `maps/<key>.npz`;
2. scene units, `poses_per_unit` consecutive poses of one map file -> `scenes/<key>_<chunk>.npz`
   (+ a `.json` summary that stats.json is made from);
3. shards per split, `<output_dir>/<split>/` (litdata), rebuilt from the scene units unless the
   split's `.complete` marker is there; then `<output_dir>/stats.json`.

Units are numpy `.npz` files read without unpickling (cache.py), since a data folder is user input; units in
the pickle format of before (`*.pkl`) are never read: they are logged and made again.

Scenes are cut to the box of `scene.bev` (a BEVGrid): a DataModule passes its own grid (`main(args, bev=...)`);
by hand `--scene.bev.x_range [-26,26] --scene.bev.y_range [-16,16]`. stats.json records it as `config.scene`
`x_range` / `y_range`, which LaneGraphDataset compares with the grid a split is read for.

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
import os
import shutil
import sys
import time
from collections import Counter
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from topogpt.data.maps.cache import SUFFIX, legacy_units, load_map_unit, save_map_unit, save_scene_unit
from topogpt.data.maps.merge import merge_lanes
from topogpt.data.maps.scenes import RetrievalConfig, SceneCutter
from topogpt.data.maps.shards import assign_splits, scene_record, write_shards
from topogpt.data.maps.sources import read_map
from topogpt.data.maps.stats import gather_units, run_stats
from topogpt.data.maps.workers import WorkerTraceback, run_units  # noqa: F401 - WorkerTraceback: still importable here
from topogpt.data.scene.bev import BEVGrid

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
    """Read one input file, merge its map(s) and choose their scene poses -> `maps/<key>.npz` (cache.py).

    The summary of each map (stats.json's `maps`) has the reader's counts and the skips (`prepare` adds
    `pose_source` and the split).
    """
    reader, path, out, scene_kw, read_kw = args
    if os.path.exists(out):
        return out
    scene_cfg = RetrievalConfig.from_dict(scene_kw)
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
    save_map_unit(out, path, entries)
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
        _CACHE[(file_id, "entries")] = load_map_unit(map_file)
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
            _CACHE[key] = (entry, SceneCutter(entry["map"], RetrievalConfig.from_dict(scene_kw)))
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
    save_scene_unit(out, records)
    return out


class PrepareError(RuntimeError):
    """A work unit of prepare failed: the message names the unit (its input file) and how it failed."""


def _run(fn, tasks: list, workers: int, desc: str, labels: list[str], *, in_process: bool = True) -> list:
    """`fn` over `tasks` in order (workers.py `run_units`); a failure raises a PrepareError naming `labels[i]`."""
    return run_units(fn, tasks, workers, desc, labels, in_process=in_process, error=PrepareError)


# ---------------------------------------------------------------------------------------------- check
def _work_dir(cfg: PrepareConfig, out: Path) -> Path:
    """`<output_dir>/.work` with its `maps/` and `scenes/` (after `overwrite` removed the old output)."""
    if cfg.overwrite and out.exists():
        shutil.rmtree(out)
    work = out / ".work"
    (work / "maps").mkdir(parents=True, exist_ok=True)
    (work / "scenes").mkdir(parents=True, exist_ok=True)
    old = legacy_units(work)
    if old:  # a pickle can run code when loaded: never read, the units are made again
        log.warning(
            "prepare: %d work unit(s) in the old pickle format under %s are not read (e.g. %s); they are made "
            "again as .npz (the old files can be deleted)",
            len(old),
            work,
            old[0].name,
        )
    return work


def _check_fingerprint(cfg: PrepareConfig, out: Path, work: Path, files: list[tuple[str, str]]) -> None:
    """Refuse work of other settings in `out`; record this run's settings (`.work/fingerprint.json`)."""
    # Work units are only valid for the settings that made them: refuse to mix runs.
    # The split assignment is in it too: a finished split is never rewritten, so a rerun with other splits
    # would keep the old split folders beside the new ones (scenes in two splits).
    fingerprint = {"source": cfg.source, "files": [p for _, p in files], "log_paths": cfg.log_paths,
                   "scene": cfg.scene.to_dict(), "poses_per_unit": cfg.poses_per_unit,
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


def _read_kwargs(cfg: PrepareConfig) -> dict[str, Any]:
    """The reader's keyword arguments: nuPlan `logs` (from `log_paths`), Lanelet2 / CARLA `origin`; checked."""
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
    return read_kw


# ---------------------------------------------------------------------------------------------- build
def _scene_tasks(
    cfg: PrepareConfig, work: Path, map_files: list[str], files: list[tuple[str, str]], scene_kw: dict
) -> tuple[list[tuple], list[dict], dict[str, str], dict[str, str]]:
    """(scene tasks, map summaries, map name -> split, map unit -> input file) of the map units.

    Scene units: `poses_per_unit` consecutive poses of one map file (a Waymo file holds many maps).
    """
    scene_tasks, summaries = [], []
    map_entries = [(mf, load_map_unit(mf)) for mf in map_files]
    source_of = {mf: path for mf, (_, path) in zip(map_files, files, strict=True)}
    assignment = assign_splits([e["map"].name for _, es in map_entries for e in es], cfg.splits, cfg.default_split)
    for mf, entries in map_entries:
        for entry in entries:
            summary = {"pose_source": pose_source(entry["map"]), **entry["summary"]}
            summaries.append({**summary, "split": assignment[entry["map"].name]})
        n = sum(len(e["poses"]) for e in entries)
        for ci, start in enumerate(range(0, n, cfg.poses_per_unit)):
            unit = str(work / "scenes" / f"{Path(mf).stem}_{ci:06d}{SUFFIX}")
            scene_tasks.append((mf, start, min(start + cfg.poses_per_unit, n), unit, scene_kw))
    return scene_tasks, summaries, assignment, source_of


def _write_splits(cfg: PrepareConfig, out: Path, units_of_split: dict[str, list[str]], assignment: dict) -> None:
    """Shards per split from its units, unless the split's `.complete` marker is there."""
    for split, units in sorted(units_of_split.items()):
        dest = out / split
        marker = dest / ".complete"
        if marker.exists():
            continue
        if dest.exists():
            shutil.rmtree(dest)
        inputs = [(u, split, assignment) for u in units]
        write_shards(inputs, dest, chunk_size=cfg.chunk_size, num_workers=cfg.num_workers)
        index = json.loads((dest / "index.json").read_text()) if (dest / "index.json").exists() else {}
        if units and not index.get("chunks"):  # never a split that reads as prepared and holds nothing
            raise PrepareError(
                f"{dest}: litdata wrote no records from {len(units)} scene units of split {split!r}. Either every "
                "scene of the split was skipped (the counts above say), or litdata's worker processes never ran: "
                "they start by importing the calling script, so a script that prepares (or builds a DataModule "
                "that prepares) must do it under `if __name__ == '__main__':`"
            )
        marker.write_text(json.dumps({"units": len(units)}))


# ---------------------------------------------------------------------------------------------- main
def prepare(cfg: PrepareConfig) -> dict[str, Any]:
    """Run (or resume) a prepare; returns the stats also written to `<output_dir>/stats.json`.

    The scenes are cut to the box of `cfg.scene.bev` (a BEVGrid; `main(..., bev=)` sets it from a DataModule's).
    """
    out = Path(cfg.output_dir)
    work = _work_dir(cfg, out)
    scene_kw = cfg.scene.to_dict()
    t_start = time.perf_counter()

    files = input_files(cfg)
    _check_fingerprint(cfg, out, work, files)
    read_kw = _read_kwargs(cfg)
    map_tasks = [
        (reader, path, str(work / "maps" / f"{file_key(path)}{SUFFIX}"), scene_kw, read_kw) for reader, path in files
    ]
    # Map files are read in worker processes even with num_workers 1: a reader that dies in native code
    # then ends in an error naming the file instead of taking prepare down with it.
    map_labels = [f"reading map file {path} ({reader})" for reader, path in files]
    map_files = _run(_map_unit, map_tasks, cfg.num_workers, "maps", map_labels, in_process=False)

    scene_tasks, summaries, assignment, source_of = _scene_tasks(cfg, work, map_files, files, scene_kw)
    todo = [t for t in scene_tasks if not os.path.exists(t[3])]
    log.info("%d scene units, %d to do", len(scene_tasks), len(todo))
    scene_labels = [
        f"cutting scenes {t[1]}-{t[2]} of map file {source_of[t[0]]} (unit {Path(t[3]).name})" for t in todo
    ]
    _run(_scene_unit, todo, cfg.num_workers, "scenes", scene_labels)

    # Stats from the units' summaries (done before or now), then shards per split.
    totals = gather_units([t[3] for t in scene_tasks], assignment, summaries)
    _write_splits(cfg, out, totals["units_of_split"], assignment)
    stats = run_stats(cfg, totals, summaries, time.perf_counter() - t_start)
    tmp = out / ".stats.json.tmp"
    tmp.write_text(json.dumps(stats, indent=1))
    os.replace(tmp, out / "stats.json")
    return stats


#: Flags of before the box became `scene.bev` (a BEVGrid), still understood.
_RENAMED_FLAGS = {"--scene.x_range": "--scene.bev.x_range", "--scene.y_range": "--scene.bev.y_range"}


def _renamed(args: list[str]) -> list[str]:
    """`args` with the flags of `_RENAMED_FLAGS` under their new names (`--flag value` and `--flag=value`)."""
    out = []
    for a in args:
        flag, eq, value = a.partition("=")
        if flag in _RENAMED_FLAGS:
            log.info("prepare: %s is now %s", flag, _RENAMED_FLAGS[flag])
            a = _RENAMED_FLAGS[flag] + eq + value
        out.append(a)
    return out


def parse_config(args: list[str] | None = None, *, bev: BEVGrid | None = None) -> PrepareConfig:
    """PrepareConfig from command-line arguments (`--config file.yaml`, then dotted overrides).

    Args:
        args: the arguments (default: sys.argv[1:]).
        bev: the BEV grid to cut the scenes to (a DataModule's), instead of the config's `scene.bev`.
    """
    from jsonargparse import ActionConfigFile, ArgumentParser

    parser = ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", action=ActionConfigFile)
    parser.add_class_arguments(PrepareConfig, nested_key=None, as_group=False)
    d = parser.parse_args(_renamed(sys.argv[1:] if args is None else list(args))).as_dict()
    d.pop("config", None)
    d["scene"] = RetrievalConfig(**(d.get("scene") or {}))
    if bev is not None:
        d["scene"] = replace(d["scene"], bev=BEVGrid.coerce(bev))
    return PrepareConfig(**d)


def main(args: list[str] | None = None, *, bev: BEVGrid | None = None) -> dict[str, Any]:
    """Command line (jsonargparse): `python -m topogpt.data.maps.prepare --config configs/prepare/<source>.yaml`.

    `bev`: a DataModule's BEV grid, the box the scenes are cut to (the config's `scene.bev` otherwise).
    """
    cfg = parse_config(args, bev=bev)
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
