"""Rendering throughput: multi-camera rigs per second on one core, on real prepared CARLA scenes.

    python benchmarks/bench_render.py [--data data/carla_half/validation] [--scenes 60] [--scale 0.125]

Renders every scene once per rig preset (`openlanev2_A`: 7 cameras, `openlanev2_B`: 6), each frame with
its own seed and calibration jitter, OpenCV on one thread (as in a loader worker), and prints frames
per second with the time split into the ground texture (marks included), the vehicles and the rest
(warps, sky, photometric changes). Goal: >= 100 seven-camera rigs per second per core at scale 1/8.
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np
from litdata import StreamingDataset

from topogpt.data.cameras.render import (
    RenderConfig,
    RoadScene,
    draw_texture,
    place_vehicles,
    render_frame,
    vehicle_views,
)
from topogpt.data.cameras.rig import camera_rig
from topogpt.data.cameras.sensors import record_bounds


def best(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default="data/carla_half/validation", help="a prepared split (litdata chunks)")
    ap.add_argument("--scenes", type=int, default=60)
    ap.add_argument("--scale", type=float, default=1 / 8)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    cv2.setNumThreads(1)
    ds = StreamingDataset(a.data)
    step = max(1, len(ds) // a.scenes)
    recs = [ds[i] for i in range(0, len(ds), step)][: a.scenes]
    scenes = [RoadScene(r["lanes"], r["edges"], bounds=record_bounds(r)) for r in recs]
    lanes = np.mean([len(s.lanes) for s in scenes])
    cfg = RenderConfig()
    marks = "the map's lane boundaries" if scenes[0].bounds is not None else "centerlines offset (no boundaries kept)"
    print(f"{len(scenes)} scenes of {a.data}, {lanes:.1f} lanes each on average, marks from {marks}; OpenCV threads: 1")
    for preset in ("openlanev2_A", "openlanev2_B"):
        rig = camera_rig(preset, a.scale)
        report(preset, rig, scenes, [rig.jittered(i) for i in range(len(scenes))], cfg, a)


def report(preset: str, rig, scenes: list, rigs: list, cfg: RenderConfig, a) -> None:
    pairs = list(zip(scenes, rigs, strict=True))
    render_frame(scenes[0], rigs[0], cfg, 0)  # warm-up (noise tile)
    t_all = best(lambda: [render_frame(s, r, cfg, i) for i, (s, r) in enumerate(pairs)], a.repeats)
    t_tex = best(lambda: [draw_texture(s, cfg, np.random.default_rng(i)) for i, s in enumerate(scenes)], a.repeats)

    def vehicles():
        for i, (s, r) in enumerate(pairs):
            v = place_vehicles(s, cfg, np.random.default_rng(i))
            vehicle_views(v, np.full((len(v), 3), 128.0), r)

    t_veh = best(vehicles, a.repeats)
    n = len(scenes)
    print(
        f"{preset} x {a.scale:g} ({rig.num_cameras} cameras, {rig.hw[1, 1]}x{rig.hw[1, 0]} px): "
        f"{n / t_all:6.1f} rigs/s ({1e3 * t_all / n:.1f} ms: texture {1e3 * t_tex / n:.1f}, vehicle placement "
        f"and projection {1e3 * t_veh / n:.1f}, warps / sky / vehicles drawn / photometric "
        f"{1e3 * (t_all - t_tex - t_veh) / n:.1f})"
    )


if __name__ == "__main__":
    main()
