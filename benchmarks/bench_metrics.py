"""Throughput of the metrics: lane level on 40 x 40-lane frames (ours vs the OpenLane-V2 devkit) and
point level on lane graphs of about 500 nodes.

    python benchmarks/bench_metrics.py [--frames 50] [--devkit-frames 20] [--repeats 5] [--reference-frames 10]
    python benchmarks/bench_metrics.py --point-trees /tmp/old   # point level of another checkout against this one
    (e.g. `git worktree add /tmp/old HEAD` before a change: both trees in their own processes, interleaved,
    best of each and their ratio)

Lane level: ours and the devkit (when importable: `pip install --no-deps -r requirements/devkit.txt`)
are timed on the same frames in the same run, interleaved (a devkit run, then ours, `--repeats`
times), best time of each; the speed-up is the ratio of the two. Ours is the batched path of
`LaneLevelMetrics` / `lane_level_metrics` (`lane_frame_records`); the frame-by-frame path
(`lane_frame_record` per frame, as `topogpt.evaluate` calls it) is timed beside it. Point level:
frames/s (best of a few runs), and against the previous exact implementation
(`tests/unit/metrics/reference_point_level.py`, same results bit for bit) on the same frames,
interleaved like the lane level. The first call loads the compiled kernels (or compiles them, about 30 s
on 2 cores, where `scripts/setup.sh` has not); it is not timed.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # this working tree's topogpt, whatever is installed
sys.path.insert(0, str(ROOT / "tests" / "unit" / "metrics"))

import devkit_oracle as devkit  # noqa: E402
import metric_frames as frames  # noqa: E402

from topogpt.metrics.functional.lane_level import (  # noqa: E402
    lane_frame_record,
    lane_frame_records,
    lane_level_compute,
)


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


def bench_lane(n: int, n_devkit: int, repeats: int = 5) -> None:
    """Lane level: ours on n frames; ours and the devkit interleaved on the first n_devkit of them."""
    data = lane_frames(n)

    def ours_run(frames):
        recs = lane_frame_records(*zip(*frames, strict=True))
        lane_level_compute(recs, scored=True)

    def per_frame_run(frames):
        recs = [lane_frame_record(gl, gt, pl, pt, c) for gl, gt, pl, pt, c in frames]
        lane_level_compute(recs, scored=True)

    ours_run(data[:2])  # warm-up
    ours = n / best_of(lambda: ours_run(data), repeats)
    per_frame = n / best_of(lambda: per_frame_run(data), repeats)
    print(
        f"lane level, 40 x 40 lanes: ours {ours:8.1f} frames/s, frame by frame {per_frame:8.1f} frames/s ({n} frames)"
    )
    ev, why = devkit.load_devkit()
    if ev is None:
        print(f"lane level: devkit not timed: {why}")
        return
    sub = data[:n_devkit]
    gts, preds = devkit.devkit_frames(*zip(*sub, strict=False))
    t_dk, t_ours, t_pf = [], [], []
    for _ in range(repeats):  # interleaved, so that both see the same load
        t_dk.append(best_of(lambda: devkit.devkit_lane_metrics(ev, gts, preds), 1))
        t_ours.append(best_of(lambda: ours_run(sub), 3))
        t_pf.append(best_of(lambda: per_frame_run(sub), 3))
    ratios = np.array(t_dk) / np.array(t_ours)
    print(
        f"lane level, the same {n_devkit} frames, {repeats} interleaved rounds, best of each: "
        f"devkit {n_devkit / min(t_dk):6.1f} frames/s, ours {n_devkit / min(t_ours):8.1f} frames/s "
        f"(frame by frame {n_devkit / min(t_pf):8.1f}); "
        f"speed-up {min(t_dk) / min(t_ours):.1f}x (frame by frame {min(t_dk) / min(t_pf):.1f}x; "
        f"per round {ratios.min():.1f}-{ratios.max():.1f}x)"
    )


def point_frames(n: int) -> tuple[list, list]:
    """n (pred, GT) LaneGraph pairs of 45 lanes x 11 points (about 495 GT nodes)."""
    rng = np.random.default_rng(1)
    preds, targets = [], []
    while len(targets) < n:
        gl, gt = frames.make_gt(rng, k=11, roads=4)
        if len(gl) < 45:
            continue
        gl, gt = gl[:45], gt[:45, :45]
        pl, pt = frames.perturb(rng, gl, gt, strength=0.5)
        targets.append(frames.to_graph(gl, gt))
        preds.append(frames.to_graph(pl, pt))
    return preds, targets


def bench_point(n: int, n_reference: int = 10, repeats: int = 5) -> None:
    try:
        from topogpt.metrics.functional.point_level import point_level_metrics
    except ImportError as e:
        print(f"point level: not timed ({e})")
        return
    preds, targets = point_frames(n)
    nodes = [t.num_lanes * t.num_points for t in targets]
    point_level_metrics(preds[:2], targets[:2])  # warm-up (loads or compiles the numba kernels)
    fps = n / best_of(lambda: point_level_metrics(preds, targets), repeats=3)
    print(f"point level, ~{int(np.mean(nodes))} lane-point nodes per GT graph: ours {fps:8.1f} frames/s ({n} frames)")
    if n_reference:
        import reference_point_level as ref  # the exact implementation before the speed work (tests)

        sub_p, sub_t = preds[:n_reference], targets[:n_reference]
        t_ref, t_ours = [], []
        for _ in range(repeats):  # interleaved, so that both see the same load
            t_ref.append(best_of(lambda: ref.point_level_metrics(sub_p, sub_t), 1))
            t_ours.append(best_of(lambda: point_level_metrics(sub_p, sub_t), 3))
        ratios = np.array(t_ref) / np.array(t_ours)
        print(
            f"point level, the same {n_reference} frames, {repeats} interleaved rounds, best of each: previous "
            f"implementation {n_reference / min(t_ref):6.1f} frames/s, ours {n_reference / min(t_ours):6.1f} frames/s; "
            f"speed-up {min(t_ref) / min(t_ours):.1f}x (per round {ratios.min():.1f}-{ratios.max():.1f}x; "
            "CGNet's networkx evaluator: 0.4-2.3 s/frame)"
        )


_TREE_TIMER = """
import pickle, sys, time
sys.path.insert(0, sys.argv[1])
from topogpt.metrics.functional.point_level import point_level_metrics
preds, targets = pickle.load(open(sys.argv[2], "rb"))
point_level_metrics(preds[:2], targets[:2])
best = float("inf")
for _ in range(int(sys.argv[3])):
    t = time.perf_counter()
    point_level_metrics(preds, targets)
    best = min(best, time.perf_counter() - t)
print(len(preds) / best)
"""


def bench_point_trees(trees: list[str], n: int, rounds: int = 3, repeats: int = 7) -> None:
    """Point level of other checkouts (e.g. `git worktree add /tmp/old <rev>`) against this one, each in its
    own process on the same frames, the processes interleaved `rounds` times, best of `repeats` in each."""
    import pickle
    import subprocess
    import tempfile

    preds, targets = point_frames(n)
    with tempfile.NamedTemporaryFile(suffix=".pkl", delete=False) as f:
        pickle.dump((preds, targets), f)
    fps: dict[str, list[float]] = {t: [] for t in [str(ROOT), *trees]}
    for _ in range(rounds):
        for tree in fps:
            cmd = [sys.executable, "-c", _TREE_TIMER, tree, f.name, str(repeats)]
            env = {**os.environ, "PYTHONPATH": tree}
            out = subprocess.run(cmd, capture_output=True, text=True, check=True, env=env)
            fps[tree].append(float(out.stdout.strip().splitlines()[-1]))
    ours = max(fps[str(ROOT)])
    for tree, v in fps.items():
        print(f"point level, {tree}: {max(v):6.1f} frames/s (rounds {min(v):.1f}-{max(v):.1f}); "
              f"this tree {ours / max(v):.2f}x")  # fmt: skip
    for tree in trees:  # the ratio of each round's pair too: both ran on the same load
        r = np.array(fps[str(ROOT)]) / np.array(fps[tree])
        print(f"point level, this tree / {tree}: best {ours:.1f} vs {max(fps[tree]):.1f} frames/s = "
              f"{ours / max(fps[tree]):.2f}x (per round {r.min():.2f}-{r.max():.2f}x; {n} frames, {rounds} "
              f"interleaved rounds, best of {repeats} runs in each)")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=50)
    ap.add_argument("--devkit-frames", type=int, default=20, help="frames both lane levels are timed on")
    ap.add_argument("--repeats", type=int, default=5, help="interleaved rounds of both comparisons")
    ap.add_argument(
        "--reference-frames", type=int, default=10, help="frames for the previous point-level code (0: skip)"
    )
    ap.add_argument("--point-trees", nargs="*", default=[], help="other checkouts: time only their point level")
    args = ap.parse_args()
    if args.point_trees:
        bench_point_trees(args.point_trees, args.frames)
        return
    bench_lane(args.frames, args.devkit_frames, args.repeats)
    bench_point(args.frames, args.reference_frames, args.repeats)


if __name__ == "__main__":
    main()
