"""What ReleaseHostMemory costs the main job: the time of a trim, and of the step after it (its freed pages fault in
again), against the other steps.

    python benchmarks/bench_release_memory.py [--steps 40] [--every 5]

Trains the main job's model (fp32, the first batches of its data) for `--steps` steps, trimming every `--every`; prints
the trainer's RSS before / after each trim, the mean trim time, the mean step time right after a trim and otherwise,
and the overhead this gives at the shipped `every_n_steps` (100).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from topogpt.cli import cli_main
from topogpt.lightning.memory import release_host_memory, rss_mb


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--every", type=int, default=5)
    a = ap.parse_args()
    args = ["--config", "configs/pretrain/base.yaml", "--config", "configs/pretrain/carla_tiny.yaml"]
    cli = cli_main([*args, "--trainer.logger=false", "--data.init_args.num_workers=0"], run=False)
    m, dm = cli.model, cli.datamodule
    dm.setup("fit")
    opt = torch.optim.AdamW(m.parameters(), lr=1e-4)
    it = iter(dm.train_dataloader())
    batches = [next(it) for _ in range(8)]
    trims, after, other = [], [], []
    trimmed = False
    for step in range(a.steps):
        t = time.perf_counter()
        out = m.losses(batches[step % 8], train=True)
        (out["loss"] + 0.5 * out["endpoint"]).backward()
        opt.step()
        opt.zero_grad()
        dt = time.perf_counter() - t
        if step >= 8:  # past the first batches' warm-up
            (after if trimmed else other).append(dt)
        trimmed = False
        if step % a.every == a.every - 1:
            r0, t = rss_mb(), time.perf_counter()
            release_host_memory()
            trims.append(time.perf_counter() - t)
            print(f"step {step}: RSS {r0:.0f} -> {rss_mb():.0f} MB in {1000 * trims[-1]:.0f} ms")
            trimmed = True
    trim, post, rest = float(np.mean(trims)), float(np.median(after)), float(np.median(other))
    per_100 = trim + max(0.0, post - rest)
    print(f"trim {1000 * trim:.0f} ms; step after a trim {post:.3f} s, other steps {rest:.3f} s (medians)")
    share = 100 * per_100 / (100 * rest)
    print(f"overhead at every_n_steps=100: {per_100:.3f} s per {100 * rest:.0f} s of steps = {share:.2f} %")


if __name__ == "__main__":
    main()
