"""Scene-cutting throughput on the CARLA towns: scenes per second per core (target >= 500).

    python benchmarks/bench_prepare.py [--pose-spacing 3 --min-pose-distance 3] [--full --workers 2]

Single process: per town, read (lanelet2), merge, cut every scene; CPU time (time.process_time) of
the scene cutting only is what "per core" means. Prints the per-town counts (lanelets, merged lanes,
forks, merges, scenes) and the lanes-per-scene distribution. `--full` also times a complete
`topogpt.data.maps.prepare` run (shards included) into a temporary directory. Never asserts anything.
"""

from __future__ import annotations

import argparse
import logging
import tempfile
import time

import numpy as np

from topogpt.data.maps.merge import merge_lanes, non_branching_joints
from topogpt.data.maps.scenes import RetrievalConfig, SceneCutter
from topogpt.data.maps.sources.carla import TOWNS, fetch_carla_maps
from topogpt.data.maps.sources.lanelet2 import read_lanelet2


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pose-spacing", type=float, default=3.0)
    ap.add_argument("--min-pose-distance", type=float, default=3.0)
    ap.add_argument("--towns", nargs="*", default=list(TOWNS))
    ap.add_argument("--full", action="store_true", help="also time a full prepare run")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    logging.disable(logging.WARNING)
    cfg = RetrievalConfig(pose_spacing=args.pose_spacing, min_pose_distance=args.min_pose_distance)
    maps = fetch_carla_maps()
    rows, lanes_per_scene = [], []
    cpu_total = 0.0
    print(
        f"{'town':>15} {'lanelets':>8} {'merged':>6} {'forks':>5} {'merges':>6} {'rings':>5} {'1in1out':>7} "
        f"{'poses':>6} {'scenes':>6} {'read s':>6} {'merge s':>7} {'cut s':>6} {'scn/s':>6}"
    )
    for town in args.towns:
        t0 = time.perf_counter()
        raw = read_lanelet2(maps / f"carla_{town}" / f"carla_{town}.osm")
        t1 = time.perf_counter()
        g = merge_lanes(raw)
        t2 = time.perf_counter()
        cutter = SceneCutter(g, cfg)
        poses = cutter.poses()
        c0 = time.process_time()
        n = [s.num_lanes for _, s in cutter.scenes(poses)]
        cpu = time.process_time() - c0
        cpu_total += cpu
        lanes_per_scene += n
        forks, merges = raw.count_forks_merges()
        rows.append(len(n))
        print(
            f"{'carla_' + town:>15} {raw.num_lanes:8d} {g.num_lanes:6d} {forks:5d} {merges:6d} {int(g.rings.sum()):5d} "
            f"{len(non_branching_joints(g)):7d} {len(poses):6d} {len(n):6d} {t1 - t0:6.2f} {t2 - t1:7.2f} {cpu:6.2f} "
            f"{len(n) / max(cpu, 1e-9):6.0f}"
        )
    v = np.array(lanes_per_scene)
    total = int(v.size)
    print(
        f"\ntotal scenes {total}, scene cutting {cpu_total:.2f} CPU s"
        f" -> {total / max(cpu_total, 1e-9):.0f} scenes/s/core"
    )
    q = np.percentile(v, [5, 25, 50, 75, 95, 99]).astype(int)
    print(
        f"lanes per scene: mean {v.mean():.2f}, "
        + ", ".join(f"p{p} {x}" for p, x in zip((5, 25, 50, 75, 95, 99), q, strict=True))
        + f", max {v.max()}"
    )
    edges = [1, 2, 5, 10, 20, 30, 40, 60, 80, 121]
    hist, _ = np.histogram(v, bins=edges)
    print("histogram: " + ", ".join(f"[{a},{b}): {h}" for a, b, h in zip(edges[:-1], edges[1:], hist, strict=False)))
    if args.full:
        from topogpt.data.maps.prepare import PrepareConfig, prepare

        with tempfile.TemporaryDirectory() as tmp:
            t = time.perf_counter()
            stats = prepare(PrepareConfig(output_dir=tmp, towns=args.towns, scene=cfg, num_workers=args.workers))
            wall = time.perf_counter() - t
        print(
            f"\nfull prepare ({args.workers} workers): {stats['scenes']} scenes in {wall:.1f} s wall "
            f"({stats['scenes'] / wall:.0f} scenes/s), {stats['scenes_per_second_per_core']} scenes/s/core in the units"
        )


if __name__ == "__main__":
    main()
