"""Training throughput: samples/s and achieved FLOP/s against this machine's measured `torch.mm` peak.

The batch is real: the built-in example scenes (`topogpt.data.scene.examples`), tokenised and rasterised, the
same tensors a DataModule yields. FLOPs per step (forward + backward) are counted once by
`torch.utils.flop_counter.FlopCounterMode` (matmuls, convolutions, attention); the timed loop is
`PretrainModule.losses` + backward + AdamW step. The peak is the best of a few square fp32 `torch.mm`
runs with the same thread count (nanoGPT `estimate_mfu` style, but measured rather than a data-sheet
number). Numbers only, no assertions.

    python benchmarks/bench_train.py                       # tiny preset
    python benchmarks/bench_train.py --model topogpt-s --batch 4 --steps 3
"""

from __future__ import annotations

import argparse
import time
import warnings

import torch
from torch.utils.flop_counter import FlopCounterMode

from topogpt.data.scene.examples import example_graphs
from topogpt.data.scene.raster import rasterize_batch
from topogpt.data.scene.tokenizer import LaneTokenizer
from topogpt.lightning import PretrainModule
from topogpt.models import count_parameters


def mm_peak(n: int = 1024, reps: int = 5, device: str = "cpu") -> float:
    """Best fp32 FLOP/s of an n x n @ n x n matmul."""
    a, b = torch.randn(n, n, device=device), torch.randn(n, n, device=device)
    torch.mm(a, b)
    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        torch.mm(a, b)
        if device == "cuda":
            torch.cuda.synchronize()
        best = min(best, time.perf_counter() - t0)
    return 2 * n**3 / best


def make_batch(batch_size: int, tokenizer: LaneTokenizer, device) -> dict:
    graphs = example_graphs()
    graphs = [graphs[i % len(graphs)] for i in range(batch_size)]
    ids, mask = tokenizer.encode_batch(graphs)
    return {
        "tokens": torch.from_numpy(ids).to(device),
        "token_mask": torch.from_numpy(mask).to(device),
        "raster": torch.from_numpy(rasterize_batch(graphs)).to(device),
        "graph": graphs,
        "null_condition": torch.zeros(batch_size, dtype=torch.bool, device=device),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="topogpt-tiny")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args()
    warnings.filterwarnings("ignore", message=".*self.log.*")  # no Trainer attached here
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    tok = LaneTokenizer()
    module = PretrainModule(args.model).to(device).train()
    cfg = module.model_config
    batch = make_batch(args.batch, tok, device)
    opt = torch.optim.AdamW(module.parameters(), lr=1e-4)

    def step() -> float:
        loss = module.losses(batch)["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return loss.detach().item()

    with FlopCounterMode(display=False) as counter:
        loss = module.losses(batch)["loss"]
        loss.backward()
    flops = counter.get_total_flops()
    step()  # warm-up
    if device.type == "cuda":
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(args.steps):
        step()
    if device.type == "cuda":
        torch.cuda.synchronize()
    dt = (time.perf_counter() - t0) / args.steps
    peak = mm_peak(device=device.type)
    lane_tokens = int(batch["token_mask"].sum())
    print(
        f"model {args.model} ({count_parameters(cfg)['total'] / 1e6:.2f} M params), device {device}, "
        f"threads {torch.get_num_threads()}"
    )
    print(
        f"batch {args.batch} scenes, {tuple(batch['tokens'].shape)} tokens ({lane_tokens} real) "
        f"+ {cfg.n_scene_tokens} scene tokens each"
    )
    print(f"step time         {dt * 1e3:9.1f} ms   ({args.steps} steps after 1 warm-up)")
    print(f"samples/s         {args.batch / dt:9.2f}")
    print(f"lane tokens/s     {lane_tokens / dt:9.1f}")
    print(f"FLOPs / step      {flops / 1e9:9.2f} GFLOP (forward + backward, FlopCounterMode)")
    print(f"achieved          {flops / dt / 1e9:9.2f} GFLOP/s")
    print(f"torch.mm peak     {peak / 1e9:9.2f} GFLOP/s (fp32, 1024^3)")
    print(f"utilisation       {flops / dt / peak * 100:9.1f} %")


if __name__ == "__main__":
    main()
