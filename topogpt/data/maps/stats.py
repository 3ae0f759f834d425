"""The stats.json of a prepare run: scene counts per split, lanes per scene, skips, the maps and the config.

Made from the summaries the scene units wrote beside themselves (`<unit>.json`: scenes, poses, CPU seconds, skips,
lanes per scene by map) and the maps' summaries, so a resumed run reports every unit, done before or now.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import asdict
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from topogpt.data.maps.prepare import PrepareConfig


def gather_units(units: list[str], assignment: dict[str, str], summaries: list[dict]) -> dict[str, Any]:
    """Totals of the scene units' summaries (`<unit>.json`, done before or now); sets each map summary's `scenes`.

    Returns units_of_split (split -> the units holding its scenes), lanes_hist (split -> lanes-per-scene
    counts), skips, scene_seconds and scenes.
    """
    units_of_split: dict[str, list[str]] = {}
    lanes_hist: dict[str, Counter] = {}
    per_map: Counter = Counter()
    skips: Counter = Counter()
    scene_seconds, n_scenes_total = 0.0, 0
    for unit in units:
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
    return {"units_of_split": units_of_split, "lanes_hist": lanes_hist, "skips": skips,
            "scene_seconds": scene_seconds, "scenes": n_scenes_total}  # fmt: skip


def _hist(c: Counter) -> dict[str, int]:
    return {str(k): int(c[k]) for k in sorted(c)}


def _describe(c: Counter) -> dict[str, float]:
    if not c:
        return {}
    v = np.repeat(np.array(list(c.keys())), np.array(list(c.values())))
    return {
        "mean": round(float(v.mean()), 2),
        **{f"p{q}": float(np.percentile(v, q)) for q in (5, 50, 95)},
        "max": int(v.max()),
    }


def run_stats(cfg: PrepareConfig, totals: dict[str, Any], summaries: list[dict], wall: float) -> dict[str, Any]:
    """The stats.json of a run from the units' totals (`gather_units`) and the map summaries."""
    lanes_hist, scene_seconds, n_scenes_total = totals["lanes_hist"], totals["scene_seconds"], totals["scenes"]
    all_hist = sum(lanes_hist.values(), Counter())
    return {
        "source": cfg.source,
        "scenes": n_scenes_total,
        "splits": {
            s: {
                "scenes": int(sum(lanes_hist.get(s, Counter()).values())),
                "lanes_per_scene": _hist(lanes_hist.get(s, Counter())),
            }
            for s in sorted(set(totals["units_of_split"]) | {cfg.default_split})
        },
        "lanes_per_scene": _hist(all_hist),
        "lanes_per_scene_summary": _describe(all_hist),
        "skips": dict(sorted(totals["skips"].items())),
        "pose_sources": dict(sorted(Counter(s["pose_source"] for s in summaries).items())),
        "maps": summaries,
        "scene_cpu_seconds": round(scene_seconds, 3),
        "scenes_per_second_per_core": round(n_scenes_total / scene_seconds, 1) if scene_seconds > 0 else None,
        "wall_seconds_this_run": round(wall, 2),
        "config": {**asdict(cfg), "scene": cfg.scene.to_dict()},
    }
