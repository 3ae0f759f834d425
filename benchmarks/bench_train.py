"""Training throughput: samples/s and achieved FLOP/s against two roofs measured in the same run.

The timed step is `PretrainModule.losses` (+ the endpoint loss where the model has one) + backward + AdamW step,
on real batches. FLOPs per step (forward + backward) are counted once by `torch.utils.flop_counter.FlopCounterMode`
(matmuls, convolutions, attention). The two roofs:

- **torch.mm peak**: the best fp32 square `torch.mm` of 1024^3 with the same threads (nanoGPT `estimate_mfu`
  style, measured rather than a data-sheet number);
- **GEMM roof on the step's shapes**: every matrix product the step runs (`mm`, `addmm`, `bmm`: forward and
  backward, recorded with their shapes) timed alone, back to back, with the same threads. Their FLOPs over that
  time is what this machine's GEMM reaches on these shapes; the step's utilisation against it says how much of
  the step is anything else (elementwise ops, convolutions, the optimizer, Python).

    python benchmarks/bench_train.py                            # tiny preset on the built-in example scenes
    python benchmarks/bench_train.py --model topogpt-s --batch 4 --steps 3
    python benchmarks/bench_train.py --main-job                 # the CPU main job's model and batches (fp32)

`--main-job` builds the model and DataModule of `configs/pretrain/base.yaml` + `configs/pretrain/carla_tiny.yaml`
(preparing data/carla_half on first use, as the main job does) and times its real training batches at the job's
precision: bf16 autocast where the CPU has native bf16 (as the CLI decides), else fp32; `--fp32` forces fp32.
Numbers only, no assertions.
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import time
import warnings
from collections import Counter
from pathlib import Path

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import FlopCounterMode

from topogpt.data.scene.examples import example_graphs
from topogpt.data.scene.raster import rasterize_batch
from topogpt.data.scene.tokenizer import LaneTokenizer
from topogpt.lightning import PretrainModule
from topogpt.models import count_parameters

ROOT = Path(__file__).resolve().parents[1]
MAIN_JOB = ["configs/pretrain/base.yaml", "configs/pretrain/carla_tiny.yaml"]
_GEMMS = {torch.ops.aten.mm.default, torch.ops.aten.addmm.default, torch.ops.aten.bmm.default}


def best_time(fn, reps: int = 5, device: str = "cpu") -> float:
    """Best seconds of `reps` calls of `fn()` after one warm-up call (synchronised on CUDA)."""
    fn()
    best = float("inf")
    for _ in range(reps):
        if device == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        fn()
        if device == "cuda":
            torch.cuda.synchronize()
        best = min(best, time.perf_counter() - t0)
    return best


def mm_peak(n: int = 1024, reps: int = 5, device: str = "cpu", dtype=torch.float32) -> float:
    """Best FLOP/s of an n x n @ n x n matmul (fp32 by default)."""
    a, b = torch.randn(n, n, device=device, dtype=dtype), torch.randn(n, n, device=device, dtype=dtype)
    return 2 * n**3 / best_time(lambda: torch.mm(a, b), reps, device)


class GemmShapes(TorchDispatchMode):
    """Records (op, dtype, input shapes, whether each input is transposed) of every matrix product it sees."""

    def __init__(self) -> None:
        super().__init__()
        self.calls: Counter = Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func in _GEMMS:
            mats = [a for a in args if isinstance(a, torch.Tensor)][-2:]
            key = (func, mats[0].dtype, *((tuple(m.shape), m.stride(-2) == 1 and m.shape[-1] > 1) for m in mats))
            if func is torch.ops.aten.addmm.default:
                key = (*key, tuple(args[0].shape))
            self.calls[key] += 1
        return func(*args, **(kwargs or {}))


def _operands(key, device):
    func, dtype, (sa, ta), (sb, tb), *bias = key

    def make(shape, transposed):
        if not transposed:
            return torch.randn(shape, device=device, dtype=dtype)
        return torch.randn((*shape[:-2], shape[-1], shape[-2]), device=device, dtype=dtype).transpose(-1, -2)

    a, b = make(sa, ta), make(sb, tb)
    if func is torch.ops.aten.addmm.default:
        return func, (torch.randn(bias[0], device=device, dtype=dtype), a, b)
    return func, (a, b)


def gemm_roof(calls: Counter, device, reps: int = 3) -> tuple[float, float]:
    """(FLOPs, best seconds) of running every recorded matrix product alone, as often as the step runs it."""
    flops, seconds = 0.0, 0.0
    for key, count in calls.items():
        func, args = _operands(key, device)
        a, b = args[-2], args[-1]
        batch = a.shape[0] if a.dim() == 3 else 1
        flops += count * 2 * batch * a.shape[-2] * a.shape[-1] * b.shape[-1]
        run = lambda f=func, xs=args, k=count: [f(*xs) for _ in range(k)]  # noqa: E731
        seconds += best_time(run, reps, device.type)
    return flops, seconds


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


def main_job(steps: int, device, fp32: bool) -> tuple[PretrainModule, list[dict], str]:
    """The main job's module, `steps` + 2 of its real training batches and the precision its trainer runs."""
    from topogpt.cli import cli_main

    args = [x for c in MAIN_JOB for x in ("--config", str(ROOT / c))]
    args += ["--trainer.logger=false", "--data.init_args.num_workers=0"] + (["--trainer.precision=32-true"] * fp32)
    cli = cli_main(args, run=False)
    cli.datamodule.prepare_data()
    cli.datamodule.setup("fit")
    batches = list(itertools.islice(iter(cli.datamodule.train_dataloader()), steps + 2))
    move = lambda b: {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in b.items()}  # noqa: E731
    return cli.model.to(device), [move(b) for b in batches], str(cli.trainer.precision)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="topogpt-tiny")
    ap.add_argument("--main-job", action="store_true", help="the CPU main job's model and real batches (fp32)")
    ap.add_argument("--fp32", action="store_true", help="--main-job: fp32 even where the job runs bf16 autocast")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args()
    warnings.filterwarnings("ignore", message=".*self.log.*")  # no Trainer attached here
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    if args.main_job:
        module, batches, precision = main_job(args.steps, device, args.fp32)
        name = f"main job (configs/pretrain/carla_tiny.yaml, {precision})"
    else:
        module = PretrainModule(args.model).to(device)
        batches = [make_batch(args.batch, LaneTokenizer(), device)] * (args.steps + 2)
        name, precision = args.model, "32-true"
    bf16 = "bf16" in precision
    autocast = lambda: torch.autocast(device.type, torch.bfloat16) if bf16 else contextlib.nullcontext()  # noqa: E731
    module.train()
    cfg = module.model_config
    opt = torch.optim.AdamW(module.parameters(), lr=1e-4)
    weight = module.hparams.get("endpoint_loss_weight", 0.0)

    def step(batch: dict) -> float:
        with autocast():
            out = module.losses(batch, train=True)
            loss = out["loss"] + weight * out["endpoint"] if "endpoint" in out else out["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return loss.detach().item()

    shapes = GemmShapes()
    with FlopCounterMode(display=False) as counter, shapes:
        with autocast():
            out = module.losses(batches[0], train=True)
            loss = out["loss"] + weight * out["endpoint"] if "endpoint" in out else out["loss"]
        loss.backward()
    module.zero_grad(set_to_none=True)
    flops = counter.get_total_flops()
    step(batches[1])  # warm-up
    if device.type == "cuda":
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    for b in batches[2:]:
        step(b)
    if device.type == "cuda":
        torch.cuda.synchronize()
    dt = (time.perf_counter() - t0) / args.steps
    peak = mm_peak(device=device.type)
    peak_bf16 = mm_peak(device=device.type, dtype=torch.bfloat16) if bf16 else None
    gemm_flops, gemm_s = gemm_roof(shapes.calls, device)
    roof = gemm_flops / gemm_s
    b0 = batches[0]
    lane_tokens = int(b0["token_mask"].sum())
    params = count_parameters(cfg)["total"] / 1e6
    print(f"model {name} ({params:.2f} M params), device {device}, threads {torch.get_num_threads()}")
    print(f"batch {tuple(b0['tokens'].shape)} tokens ({lane_tokens} real) + {cfg.n_scene_tokens} scene tokens each")
    print(f"step time         {dt * 1e3:9.1f} ms   ({args.steps} steps after 1 warm-up)")
    print(f"samples/s         {b0['tokens'].shape[0] / dt:9.2f}")
    print(f"FLOPs / step      {flops / 1e9:9.2f} GFLOP (forward + backward, FlopCounterMode)")
    print(f"achieved          {flops / dt / 1e9:9.2f} GFLOP/s")
    print(f"torch.mm peak     {peak / 1e9:9.2f} GFLOP/s (fp32, 1024^3)   utilisation {flops / dt / peak * 100:5.1f} %")
    if peak_bf16:
        use = flops / dt / peak_bf16 * 100
        print(f"torch.mm peak     {peak_bf16 / 1e9:9.2f} GFLOP/s (bf16, 1024^3)   utilisation {use:5.1f} %")
    print(
        f"GEMM roof, shapes {roof / 1e9:9.2f} GFLOP/s ({sum(shapes.calls.values())} products of "
        f"{len(shapes.calls)} shapes: {gemm_s * 1e3:.1f} ms alone)   utilisation {flops / dt / roof * 100:5.1f} %"
    )


if __name__ == "__main__":
    main()
