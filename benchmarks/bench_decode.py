"""Decoding throughput: KV-cached vs full recompute, `--tokens` lane tokens (default 600), batch 1 and 16; with
`--vs-hf`, our real decoding against Hugging Face's in the same run.

Cached: one `prefill` (scene prefix + SOS) then `--tokens` - 1 `decode_step`s, timed end to end.
Uncached: every step recomputes the whole [scene ; lane] sequence (LM head on the last position only),
which is what decoding without a cache costs. Timing all 600 steps of that is slow on a CPU, so by
default the step time is measured at `--samples` evenly spaced lengths and integrated (trapezoid) over
the 600 steps; `--full-uncached` times every step instead. Both paths feed the same random tokens (the
cost does not depend on the values). Numbers only, no assertions.

    python benchmarks/bench_decode.py                     # tiny preset, CPU
    python benchmarks/bench_decode.py --model topogpt-s --batch 1
    python benchmarks/bench_decode.py --model topogpt-s --vs-hf   # `generate` against LlamaForCausalLM.generate

`--vs-hf` times `topogpt.generate.generate` as validation and predict run it (greedy, the lane grammar's masks,
the KV cache) against `transformers`' `LlamaForCausalLM.generate` (greedy, its dynamic cache) of the same width,
depth, heads, FFN and vocabulary, random init, both from the same scene prefix (`inputs_embeds` for HF) to the
same length: the full sequence of `max_lanes` lanes (EOS is held back until the grammar allows nothing else, so
a random model decodes every lane; HF runs with `min_new_tokens`). Interleaved rounds, best of each; the ratio is
ours over HF in tokens/s. Needs `transformers` (not a dependency of the package).

The same run measures this machine's roofs and prints ours against them: the GEMM roof (the best fp32
`torch.mm` of 1024^3, as benchmarks/bench_train.py, over the FLOPs of a token: every Linear's weights twice, plus
the attention over the average cached length) and the bandwidth roof (the best read of a 1 GiB tensor, `sum`,
over the bytes a decode step must read: every Linear's weights once per step, plus the keys and values cached so
far, averaged over the decode). At B = 1 the weights dominate the bytes; at B = 16 the KV cache of the S preset's
8 x 64 heads (up to 762 positions) outweighs them. The phases of a step do not overlap (the matrix products, then
the attention's read of the cache), so the step's own roof is their sum ("step roof"): the products at the
slower of the mm peak and the read bandwidth, plus the cache read at the bandwidth. The matrix-vector products
of B = 1 stream their weights slower than `sum` reads memory; the "GEMV bandwidth" line measures that rate
(`F.linear` of one row over 94 MB of weights, beyond the caches) and the B = 1 roof at it.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

from topogpt.config import ModelConfig
from topogpt.data.scene.bev import SpecialToken
from topogpt.generate import generate
from topogpt.models import ALST, SceneEncoder, count_parameters

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_train import best_time, mm_peak  # noqa: E402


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


@torch.no_grad()
def ours_generate_time(alst: ALST, prefix: torch.Tensor, grid) -> tuple[float, int]:
    """(seconds, new tokens per row) of one greedy `generate` over the whole lane budget."""
    eos = torch.zeros(alst.lm_head.out_features, device=prefix.device)
    eos[int(SpecialToken.EOS)] = -1e4  # EOS last among what the grammar allows: a random model decodes every lane
    hold_eos = alst.lm_head.register_forward_hook(lambda module, inputs, out: out + eos)
    try:
        _sync(prefix.device)
        t0 = time.perf_counter()
        out = generate(alst, prefix, grid, stop_check_every=10)
        _sync(prefix.device)
        dt = time.perf_counter() - t0
    finally:
        hold_eos.remove()
    assert int(out.num_lanes.min()) == int(out.num_lanes.max()), out.num_lanes  # every row decodes every lane
    return dt, int(out.ids.shape[1]) - 1


@torch.no_grad()
def hf_model(cfg: ModelConfig, device: torch.device):
    """LlamaForCausalLM of the ALST's sizes (random init, eval, fp32)."""
    from transformers import LlamaConfig, LlamaForCausalLM

    hf = LlamaConfig(
        vocab_size=cfg.padded_vocab_size, hidden_size=cfg.n_embd, intermediate_size=cfg.intermediate_size,
        num_hidden_layers=cfg.n_layer, num_attention_heads=cfg.n_head, num_key_value_heads=cfg.n_query_groups,
        max_position_embeddings=cfg.n_scene_tokens + cfg.block_size + 8, tie_word_embeddings=False,
        pad_token_id=0, bos_token_id=1, eos_token_id=int(SpecialToken.EOS),
    )  # fmt: skip
    return LlamaForCausalLM(hf).to(device).eval()


@torch.no_grad()
def hf_generate_time(model, prefix: torch.Tensor, new_tokens: int) -> float:
    """Seconds of `generate` (greedy, cached) from the prefix embeddings to exactly `new_tokens` tokens."""
    _sync(prefix.device)
    t0 = time.perf_counter()
    out = model.generate(
        inputs_embeds=prefix, max_new_tokens=new_tokens, min_new_tokens=new_tokens, do_sample=False,
        use_cache=True, attention_mask=torch.ones(prefix.shape[:2], dtype=torch.long, device=prefix.device),
    )  # fmt: skip
    _sync(prefix.device)
    assert out.shape[1] == new_tokens, out.shape  # the benchmark's premise, not a time
    return time.perf_counter() - t0


def read_bandwidth(gib: float = 1.0, reps: int = 5, device: str = "cpu") -> float:
    """Best bytes/s of reading a `gib` GiB float32 tensor (`sum`), this process's threads."""
    x = torch.ones(int(gib * 2**30) // 4, device=device)
    return x.numel() * 4 / best_time(x.sum, reps, device)


def gemv_bandwidth(reps: int = 5, device: str = "cpu") -> float:
    """Best bytes/s of one-row `F.linear` products over 30 weights of 1536 x 512 (94 MB, beyond the caches)."""
    weights = [torch.randn(1536, 512, device=device) for _ in range(30)]
    x = torch.randn(1, 512, device=device)
    seconds = best_time(lambda: [torch.nn.functional.linear(x, w) for w in weights], reps, device)
    return sum(w.numel() * 4 for w in weights) / seconds


def roofs(alst: ALST, batch: int, new_tokens: int, peak: float, bandwidth: float) -> tuple[float, float, float]:
    """(GEMM, bandwidth, step) roofs in tokens/s of decoding `new_tokens` after the scene prefix at `batch`."""
    cfg = alst.config
    weights = sum(m.weight.numel() for m in alst.modules() if isinstance(m, torch.nn.Linear))
    cached = cfg.n_scene_tokens + 1 + new_tokens / 2  # average keys per step
    flops = 2 * weights + 4 * cfg.n_layer * cfg.n_head * cfg.head_size * cached  # per token
    kv_bytes = 4 * 2 * cfg.n_layer * batch * cfg.n_query_groups * cfg.head_size * cached  # per step
    step_bytes = 4 * weights + kv_bytes
    step = max(batch * 2 * weights / peak, 4 * weights / bandwidth) + kv_bytes / bandwidth  # seconds
    return peak / flops, bandwidth / step_bytes * batch, batch / step


def vs_hf(cfg: ModelConfig, device: torch.device, batches: list[int], rounds: int) -> None:
    """Print ours against HF, tokens/s per batch size (interleaved rounds, best of each), and both roofs."""
    torch.manual_seed(0)
    enc, alst, hf = SceneEncoder(cfg).to(device).eval(), ALST(cfg).to(device).eval(), hf_model(cfg, device)
    peak, bandwidth = mm_peak(device=device.type), read_bandwidth(device=device.type)
    gemv = gemv_bandwidth(device=device.type)
    print(
        f"roofs: torch.mm {peak / 1e9:.1f} GFLOP/s (fp32, 1024^3), read bandwidth {bandwidth / 1e9:.1f} GB/s, "
        f"GEMV bandwidth {gemv / 1e9:.1f} GB/s"
    )
    print(
        f"{'batch':>5} {'new tokens':>10} {'ours tok/s':>11} {'HF tok/s':>9} {'ours / HF':>10} "
        f"{'GEMM roof':>10} {'% of it':>8} {'BW roof':>8} {'% of it':>8} {'step roof':>9} {'% of it':>8}"
    )
    for b in batches:
        with torch.no_grad():
            prefix, grid = enc(torch.randn(b, 2, *cfg.raster_size, device=device))
        ours_generate_time(alst, prefix, grid)  # warm-up
        best_ours, best_hf, n = float("inf"), float("inf"), 0
        for _ in range(rounds):
            dt, n = ours_generate_time(alst, prefix, grid)
            best_ours = min(best_ours, dt)
            best_hf = min(best_hf, hf_generate_time(hf, prefix, n))
        ours, theirs = b * n / best_ours, b * n / best_hf
        gemm, bw, both = roofs(alst, b, n, peak, bandwidth)
        print(
            f"{b:>5} {n:>10} {ours:>11.1f} {theirs:>9.1f} {ours / theirs:>9.2f}x "
            f"{gemm:>10.1f} {ours / gemm * 100:>7.1f}% {bw:>8.1f} {ours / bw * 100:>7.1f}% "
            f"{both:>9.1f} {ours / both * 100:>7.1f}%"
        )
        if b == 1:
            at_gemv = roofs(alst, b, n, peak, gemv)[1]
            share = ours / at_gemv * 100
            print(f"{'':>5} B = 1 at the GEMV bandwidth: roof {at_gemv:.1f} tokens/s, ours {share:.1f} % of it")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="topogpt-tiny")
    ap.add_argument("--tokens", type=int, default=600)
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 16])
    ap.add_argument("--samples", type=int, default=7, help="lengths sampled for the uncached estimate")
    ap.add_argument("--full-uncached", action="store_true")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--vs-hf", action="store_true", help="our generate against HF's LlamaForCausalLM.generate")
    ap.add_argument("--rounds", type=int, default=2, help="--vs-hf: interleaved rounds")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    cfg = ModelConfig.from_name(args.model)
    if args.tokens > cfg.block_size:
        raise SystemExit(f"--tokens {args.tokens} > block_size {cfg.block_size}")
    if args.vs_hf:
        print(
            f"model {args.model}, device {device}, threads {torch.get_num_threads()}, {cfg.n_scene_tokens} scene tokens"
        )
        vs_hf(cfg, device, args.batch, args.rounds)
        return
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
