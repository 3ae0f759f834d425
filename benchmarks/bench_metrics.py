"""Throughput of the metrics: lane level on 40 x 40-lane frames (ours vs the OpenLane-V2 devkit) and
point level on lane graphs of about 500 nodes.

    python benchmarks/bench_metrics.py [--frames 50] [--devkit-frames 10] [--reference-frames 10]

Prints frames/s (best of a few runs); the devkit is timed on the same frames when it is importable
(`pip install --no-deps -r requirements/devkit.txt`), the point level also against the previous
exact implementation (`tests/unit/metrics/reference_point_level.py`, same results bit for bit).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "unit" / "metrics"))

import devkit_oracle as devkit  # noqa: E402
import metric_frames as frames  # noqa: E402

from topogpt.metrics.functional.lane_level import lane_frame_record, lane_level_compute  # noqa: E402


def lane_frames(n: int, lanes: int = 40, seed: int = 0):
    """n frames with exactly `lanes` GT and `lanes` predicted lanes."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        gl, gt = frames.make_gt(rng, roads=4)
        if len(gl) < lanes:
            continue
        gl, gt = gl[:lanes], gt[:lanes, :lanes]
        pl, pt = frames.perturb(rng, gl, gt)
        while len(pl) < lanes:  # top up with false positives
            extra, _ = frames.make_road(rng)
            pl = np.concatenate([pl, extra[: lanes - len(pl)]])
            pt = np.pad(pt, ((0, len(pl) - len(pt)), (0, len(pl) - len(pt))))
        out.append((gl, gt, pl[:lanes], pt[:lanes, :lanes], rng.permutation(lanes) / lanes + 0.01))
    return out


def best_of(fn, repeats: int = 3) -> float:
    """Shortest wall time of `repeats` runs (the machine may be shared)."""
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def bench_lane(n: int, n_devkit: int) -> None:
    data = lane_frames(n)

    def ours_run():
        recs = [lane_frame_record(gl, gt, pl, pt, c) for gl, gt, pl, pt, c in data]
        lane_level_compute(recs, scored=True)

    ours = n / best_of(ours_run)
    print(f"lane level, 40 x 40 lanes: ours   {ours:8.1f} frames/s ({n} frames)")
    ev, why = devkit.load_devkit()
    if ev is None:
        print(f"lane level: devkit not timed: {why}")
        return
    sub = data[:n_devkit]
    gts, preds = devkit.devkit_frames(*zip(*sub, strict=False))
    dk = n_devkit / best_of(lambda: devkit.devkit_lane_metrics(ev, gts, preds))
    print(f"lane level, 40 x 40 lanes: devkit {dk:8.1f} frames/s ({n_devkit} frames); speed-up {ours / dk:.1f}x")


def bench_point(n: int, n_reference: int = 10) -> None:
    try:
        from topogpt.metrics.functional.point_level import point_level_metrics
    except ImportError as e:
        print(f"point level: not timed ({e})")
        return
    rng = np.random.default_rng(1)
    preds, targets, nodes = [], [], []
    while len(targets) < n:
        gl, gt = frames.make_gt(rng, k=11, roads=4)
        if len(gl) < 45:
            continue
        gl, gt = gl[:45], gt[:45, :45]
        pl, pt = frames.perturb(rng, gl, gt, strength=0.5)
        targets.append(frames.to_graph(gl, gt))
        preds.append(frames.to_graph(pl, pt))
        nodes.append(targets[-1].num_lanes * targets[-1].num_points)
    point_level_metrics(preds[:2], targets[:2])  # warm-up
    fps = n / best_of(lambda: point_level_metrics(preds, targets), repeats=2)
    print(f"point level, ~{int(np.mean(nodes))} lane-point nodes per GT graph: ours {fps:8.1f} frames/s ({n} frames)")
    if n_reference:
        import reference_point_level as ref  # the exact implementation before the speed work (tests)

        sub_p, sub_t = preds[:n_reference], targets[:n_reference]
        ref_fps = n_reference / best_of(lambda: ref.point_level_metrics(sub_p, sub_t), repeats=2)
        ours_sub = n_reference / best_of(lambda: point_level_metrics(sub_p, sub_t), repeats=2)
        print(
            f"point level, first {n_reference} frames: ours {ours_sub:8.1f} frames/s, previous implementation "
            f"{ref_fps:8.1f} frames/s; speed-up {ours_sub / ref_fps:.1f}x (CGNet's networkx evaluator: 0.4-2.3 s/frame)"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=50)
    ap.add_argument("--devkit-frames", type=int, default=10)
    ap.add_argument(
        "--reference-frames", type=int, default=10, help="frames for the previous point-level code (0: skip)"
    )
    args = ap.parse_args()
    bench_lane(args.frames, args.devkit_frames)
    bench_point(args.frames, args.reference_frames)


if __name__ == "__main__":
    main()
