"""Sample pipeline throughput: augment + condition degradation + rasterize + tokenize, on one core.

    python benchmarks/bench_sample_pipeline.py [--scenes 2000]

Scenes are the built-in 4-way junction layouts (44 and 32 lanes x 20 points) seen from random ego
poses, i.e. about 40 lanes per scene as in the paper's map data. Prints scenes/s per stage, for
the whole pipeline scene by scene, and for `SampleBuilder`, the batched version that the
DataModules' collate runs in the loader workers.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from topogpt.data.batches.augment import ConditionDegradation, GlobalAugment  # noqa: E402
from topogpt.data.batches.pipeline import SampleBuilder  # noqa: E402
from topogpt.data.scene.examples import example_graphs  # noqa: E402
from topogpt.data.scene.raster import Rasterizer  # noqa: E402
from topogpt.data.scene.tokenizer import LaneTokenizer  # noqa: E402


def _rate(fn, items, repeat: int = 3) -> float:
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        for x in items:
            fn(x)
        best = min(best, time.perf_counter() - t)
    return len(items) / best


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--scenes", type=int, default=2000)
    args = p.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})  # one core
    base = [g for g in example_graphs() if g.name.startswith("intersection")]
    scenes = [base[i % len(base)] for i in range(args.scenes)]
    lanes = np.mean([g.num_lanes for g in scenes])
    aug, cd, ras, tok = GlobalAugment(), ConditionDegradation(), Rasterizer(), LaneTokenizer()
    cv = Rasterizer(backend="opencv")
    rng = np.random.default_rng(0)
    bev = tok.bev

    def crop(g):
        return g.crop(bev.x_range, bev.y_range)

    augmented = [crop(aug(g, rng)) for g in scenes]

    def sample(g):
        a = crop(aug(g, rng))
        c = cd(a, rng)
        return ras(c.graph), tok.encode(a)

    print(f"{len(scenes)} scenes, {lanes:.1f} lanes x 20 points on average, one core")
    print(f"  augment (mirror/rotate/shift + crop): {_rate(lambda g: crop(aug(g, rng)), scenes):9.0f} scenes/s")
    print(f"  condition degradation:                {_rate(lambda g: cd(g, rng), augmented):9.0f} scenes/s")
    print(f"  rasterize, numpy backend:             {_rate(ras, augmented):9.0f} scenes/s")
    print(f"  rasterize, opencv backend (loop):     {_rate(cv, augmented[:300], repeat=1):9.0f} scenes/s")
    batch = [augmented[i : i + 64] for i in range(0, len(augmented), 64)]
    print(f"  rasterize, numpy, batches of 64:      {_rate(ras.batch, batch) * 64:9.0f} scenes/s")
    print(f"  tokenize (Bezier fit + quantise):     {_rate(tok.encode, augmented):9.0f} scenes/s")
    print(f"  whole pipeline, scene by scene:       {_rate(sample, scenes):9.0f} scenes/s")
    pipe = SampleBuilder(tok, aug, cd)
    for bs in (16, 64, 128):
        batches = [scenes[i : i + bs] for i in range(0, len(scenes), bs)]
        rate = _rate(lambda b: pipe(b, rng), batches) * bs
        print(f"  whole pipeline, SampleBuilder B={bs:<4d}  {rate:9.0f} scenes/s   (what the DataLoader runs)")


if __name__ == "__main__":
    main()
