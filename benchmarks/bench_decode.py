"""Decoding throughput: KV-cached vs full recompute, `--tokens` lane tokens (default 600), batch 1 and 16.

Cached: one `prefill` (scene prefix + SOS) then `--tokens` - 1 `decode_step`s, timed end to end.
Uncached: every step recomputes the whole [scene ; lane] sequence (LM head on the last position only),
which is what decoding without a cache costs. Timing all 600 steps of that is slow on a CPU, so by
default the step time is measured at `--samples` evenly spaced lengths and integrated (trapezoid) over
the 600 steps; `--full-uncached` times every step instead. Both paths feed the same random tokens (the
cost does not depend on the values). Numbers only, no assertions.

    python benchmarks/bench_decode.py                     # tiny preset, CPU
    python benchmarks/bench_decode.py --model topogpt-s --batch 1
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from topogpt.config import ModelConfig
from topogpt.models import ALST, SceneEncoder, count_parameters


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


@torch.no_grad()
def cached_time(alst: ALST, prefix: torch.Tensor, grid, tokens: torch.Tensor) -> float:
    """Seconds for prefill + (T - 1) cached steps."""
    b, t = tokens.shape
    alst.set_kv_cache(b)
    _sync(prefix.device)
    t0 = time.perf_counter()
    alst.prefill(prefix, tokens[:, :1], grid)
    for k in range(1, t):
        alst.decode_step(tokens[:, k], k, grid)
    _sync(prefix.device)
    dt = time.perf_counter() - t0
    alst.clear_kv_cache()
    return dt


@torch.no_grad()
def uncached_step_time(
    alst: ALST, prefix: torch.Tensor, grid, tokens: torch.Tensor, length: int, reps: int = 2
) -> float:
    """Seconds of one full-recompute step with `length` lane tokens (best of reps)."""
    best = float("inf")
    for _ in range(reps):
        _sync(prefix.device)
        t0 = time.perf_counter()
        alst(prefix, tokens[:, :length], grid, last_only=True)
        _sync(prefix.device)
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="topogpt-tiny")
    ap.add_argument("--tokens", type=int, default=600)
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 16])
    ap.add_argument("--samples", type=int, default=7, help="lengths sampled for the uncached estimate")
    ap.add_argument("--full-uncached", action="store_true")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    cfg = ModelConfig.from_name(args.model)
    if args.tokens > cfg.block_size:
        raise SystemExit(f"--tokens {args.tokens} > block_size {cfg.block_size}")
    enc, alst = SceneEncoder(cfg).to(device).eval(), ALST(cfg).to(device).eval()
    n_params = count_parameters(cfg)["total"]
    print(
        f"model {args.model} ({n_params / 1e6:.2f} M params), device {device}, threads {torch.get_num_threads()}, "
        f"{cfg.n_scene_tokens} scene tokens + {args.tokens} lane tokens"
    )
    print(f"{'batch':>5} {'cached tok/s':>13} {'uncached tok/s':>15} {'speed-up':>9}  uncached method")
    for b in args.batch:
        with torch.no_grad():
            prefix, grid = enc(torch.randn(b, 2, *cfg.raster_size, device=device))
        tokens = torch.randint(4, cfg.vocab_size, (b, args.tokens), device=device)
        cached_time(alst, prefix, grid, tokens[:, :8])  # warm-up
        tc = cached_time(alst, prefix, grid, tokens)
        if args.full_uncached:
            tu = sum(uncached_step_time(alst, prefix, grid, tokens, k, reps=1) for k in range(1, args.tokens + 1))
            how = f"all {args.tokens} steps timed"
        else:
            lengths = np.unique(np.linspace(1, args.tokens, args.samples).round().astype(int))
            times = [uncached_step_time(alst, prefix, grid, tokens, int(k)) for k in lengths]
            steps = np.arange(1, args.tokens + 1)
            tu = float(np.interp(steps, lengths, times).sum())
            how = f"{len(lengths)} lengths timed, interpolated over {args.tokens} steps"
        n = b * args.tokens
        print(f"{b:>5} {n / tc:>13.1f} {n / tu:>15.1f} {tu / tc:>8.1f}x  {how}")


if __name__ == "__main__":
    main()
