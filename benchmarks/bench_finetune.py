"""The fine-tuning step of the CPU job, this tree against another checkout, side by side in one run.

The model and data are the CPU job's (configs/finetune/base.yaml + carla_tiny.yaml: batch 4, subset A's seven
cameras at 1/16, ResNet-18, Simple-BEV lift, flow adapter, LoRA'd ALST), built through `topogpt.cli` from a
pre-training checkpoint (`--pretrained`) and a prepared CARLA root (`--data-dir`, configs/prepare/carla.yaml at the
main job's box). A step is `FinetuneModule.losses(train=True)` + backward + AdamW + the LR schedule, in fp32 (or
bf16 autocast, `--precision bf16`, as `trainer.precision: bf16-mixed` runs it), on real batches of the DataModule's
train loader (read once, before timing: the data pipeline is not timed).

Each tree runs in a worker process of its own (`PYTHONPATH` = that tree), both alive at once; the parent makes them
take turns, `--steps` steps each per round, for `--rounds` rounds, and prints the best and median step time of each
and their ratio. `--losses N` instead runs N steps in each tree from the same seed on the same batches and prints
the largest absolute and relative difference of the losses. Numbers only, no assertions.

    git worktree add /tmp/ft_old <commit>
    python benchmarks/bench_finetune.py --other /tmp/ft_old --pretrained <pretrain>/last.ckpt \
        --data-dir data/carla_half
    python benchmarks/bench_finetune.py --other /tmp/ft_old ... --losses 200
    python benchmarks/bench_finetune.py --other . --threads 1 --other-threads 2 ... --losses 200  # the noise floor
    python benchmarks/bench_finetune.py --other . --other-precision bf16 ...     # fp32 against bf16 autocast
    python benchmarks/bench_finetune.py --profile ...   # torch.profiler table of this tree's step
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]
KEYS = ("loss", "lane", "flow", "align")


# ------------------------------------------------------------------------------------------- worker
def _build(tree: Path, pretrained: str, data_dir: str, seed: int, threads: int = 0):
    """The CPU job's module, optimizer and schedule, and its train loader, as the CLI builds them."""
    import torch
    from lightning.pytorch import seed_everything

    from topogpt.cli import cli_main

    cfg = tree / "configs" / "finetune"
    sys.argv = sys.argv[:1]  # the CLI reads only the arguments below
    cli = cli_main(
        ["--config", str(cfg / "base.yaml"), "--config", str(cfg / "carla_tiny.yaml"),
         f"--model.init_args.pretrained={pretrained}", f"--data.init_args.data_dir={data_dir}",
         "--data.init_args.prepare_config=null", "--trainer.logger=false", "--trainer.callbacks=[]",
         "--trainer.enable_progress_bar=false", f"--seed_everything={seed}"],
        run=False,
    )  # fmt: skip
    model, dm = cli.model, cli.datamodule
    dm.setup("fit")
    seed_everything(seed)
    opt_cfg = model.configure_optimizers()
    opt, sched = opt_cfg["optimizer"], opt_cfg["lr_scheduler"]["scheduler"]
    if getattr(sched, "max_steps", 0) is None:
        sched.set_max_steps_from_trainer(cli.trainer.max_steps)
    if threads:
        torch.set_num_threads(threads)
    return model.train(), opt, sched, dm.train_dataloader()


def _batches(loader, n: int) -> list[dict]:
    out = []
    while len(out) < n:
        for b in loader:
            out.append(b)
            if len(out) == n:
                break
    return out


def _step(model, opt, sched, batch, bf16: bool = False) -> dict[str, float]:
    import contextlib

    import torch

    with torch.autocast("cpu", torch.bfloat16) if bf16 else contextlib.nullcontext():  # Lightning's bf16-mixed
        out = model.losses(batch, train=True)
    opt.zero_grad(set_to_none=True)
    out["loss"].backward()
    opt.step()
    sched.step()
    return {k: float(out[k].detach()) for k in KEYS if k in out}


def worker(args: argparse.Namespace) -> None:
    """Read commands from stdin ("time N", "losses N", "quit"), answer one JSON line each."""
    import torch

    tree = Path(args.tree)
    model, opt, sched, loader = _build(tree, args.pretrained, args.data_dir, args.seed, args.threads)
    if args.mode == "losses":
        batches = _batches(loader, args.losses)
    else:
        batches = _batches(loader, args.batches)
        for b in batches[:2]:  # warm-up
            _step(model, opt, sched, b, args.precision == "bf16")
    import topogpt

    print(json.dumps({"ready": topogpt.__file__, "threads": torch.get_num_threads()}), flush=True)
    i = 0
    for line in sys.stdin:
        cmd, n = (line.split() + ["0"])[:2]
        if cmd == "quit":
            break
        times, losses = [], []
        for _ in range(int(n)):
            t0 = time.perf_counter()
            losses.append(_step(model, opt, sched, batches[i % len(batches)], args.precision == "bf16"))
            times.append(time.perf_counter() - t0)
            i += 1
        print(json.dumps({"times": times, "losses": losses}), flush=True)


def profile(args: argparse.Namespace) -> None:
    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as torch_profile

    model, opt, sched, loader = _build(HERE, args.pretrained, args.data_dir, args.seed, args.threads)
    batches = _batches(loader, args.batches)
    bf16 = args.precision == "bf16"
    for b in batches:  # warm-up
        _step(model, opt, sched, b, bf16)
    with torch_profile(activities=[ProfilerActivity.CPU], record_shapes=False) as prof:
        for i in range(args.steps):
            _step(model, opt, sched, batches[i % len(batches)], bf16)
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=args.rows))
    if args.trace:
        prof.export_chrome_trace(args.trace)


# ------------------------------------------------------------------------------------------- parent
class Worker:
    def __init__(
        self, tree: Path, args: argparse.Namespace, mode: str, threads: int | None = None, precision: str | None = None
    ) -> None:
        cmd = [sys.executable, __file__, "--worker", "--tree", str(tree), "--mode", mode,
               "--pretrained", args.pretrained, "--data-dir", args.data_dir, "--seed", str(args.seed),
               "--batches", str(args.batches), "--losses", str(args.losses),
               "--threads", str(args.threads if threads is None else threads),
               "--precision", precision or args.precision]  # fmt: skip
        env = {**os.environ, "PYTHONPATH": str(tree)}
        self.tree = tree
        self.proc = subprocess.Popen(cmd, env=env, cwd=tree, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        self.ready = self._read()

    def _read(self) -> dict:
        while True:
            line = self.proc.stdout.readline()
            if not line:
                raise RuntimeError(f"worker of {self.tree} ended (exit {self.proc.wait()})")
            if line.startswith("{"):
                return json.loads(line)

    def ask(self, cmd: str) -> dict:
        self.proc.stdin.write(cmd + "\n")
        self.proc.stdin.flush()
        return self._read()

    def close(self) -> None:
        self.proc.stdin.write("quit\n")
        self.proc.stdin.close()
        self.proc.wait()


def compare_losses(this: Worker, other: Worker, n: int) -> None:
    a, b = this.ask(f"time {n}")["losses"], other.ask(f"time {n}")["losses"]
    print(f"{n} steps, losses of this tree against {other.tree}")
    for key in KEYS:
        x = [r[key] for r in a if key in r]
        y = [r[key] for r in b if key in r]
        if not x:
            continue
        diff = [abs(p - q) for p, q in zip(x, y, strict=True)]
        rel = [d / max(abs(q), 1e-12) for d, q in zip(diff, y, strict=True)]
        worst = max(range(len(rel)), key=rel.__getitem__)
        print(f"  {key:6s} first {x[0]:.6f} / {y[0]:.6f}  last {x[-1]:.6f} / {y[-1]:.6f}  "
              f"max |diff| {max(diff):.3e}  max rel {max(rel):.3e} (step {worst})")  # fmt: skip
        marks = [i for i in (0, 1, 2, 5, 10, 20, 50, 100, 200) if i < len(rel)]
        print("         rel diff by step: " + "  ".join(f"{i}: {max(rel[: i + 1]):.1e}" for i in marks))


def compare_times(this: Worker, other: Worker, rounds: int, steps: int) -> None:
    times: dict[str, list[float]] = {"this": [], "other": []}
    for r in range(rounds):
        order = ((this, "this"), (other, "other")) if r % 2 == 0 else ((other, "other"), (this, "this"))
        for w, name in order:
            times[name] += w.ask(f"time {steps}")["times"]
    best = {k: min(v) for k, v in times.items()}
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"step time, {rounds} interleaved rounds x {steps} steps, threads {this.ready['threads']}")
    print(f"  this  {HERE}: best {best['this'] * 1e3:8.1f} ms  median {med['this'] * 1e3:8.1f} ms")
    print(f"  other {other.tree}: best {best['other'] * 1e3:8.1f} ms  median {med['other'] * 1e3:8.1f} ms")
    print(f"  other / this: best {best['other'] / best['this']:.2f}x  median {med['other'] / med['this']:.2f}x")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--other", help="another checkout of the repository (e.g. a git worktree of an older commit)")
    ap.add_argument("--pretrained", required=True, help="a PretrainModule checkpoint of the main job's model")
    ap.add_argument("--data-dir", required=True, help="a prepared CARLA root at the main job's box")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--steps", type=int, default=3, help="steps per round (timing) or profiled steps")
    ap.add_argument("--batches", type=int, default=4, help="distinct batches the timed steps cycle through")
    ap.add_argument("--losses", type=int, default=0, help="compare the losses of this many steps instead")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument(
        "--other-threads",
        type=int,
        help="the other tree's threads (default --threads): with --other "
        "naming this tree, the losses' float32 noise floor (same code, another summation order)",
    )
    ap.add_argument("--precision", choices=("fp32", "bf16"), default="fp32", help="bf16: autocast, as bf16-mixed")
    ap.add_argument("--other-precision", choices=("fp32", "bf16"), help="the other tree's (default --precision)")
    ap.add_argument("--profile", action="store_true", help="profile this tree's step (torch.profiler)")
    ap.add_argument("--rows", type=int, default=30)
    ap.add_argument("--trace", help="also write a Chrome trace here (with --profile)")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--tree", help=argparse.SUPPRESS)
    ap.add_argument("--mode", default="time", help=argparse.SUPPRESS)
    args = ap.parse_args()
    args.pretrained = str(Path(args.pretrained).resolve())
    args.data_dir = str(Path(args.data_dir).resolve())
    if args.worker:
        return worker(args)
    if args.profile:
        return profile(args)
    mode = "losses" if args.losses else "time"
    this = Worker(HERE, args, mode)
    other = (
        Worker(Path(args.other).resolve(), args, mode, args.other_threads, args.other_precision) if args.other else None
    )
    print(f"this: {this.ready['ready']}" + (f", other: {other.ready['ready']}" if other else ""))
    try:
        if other is None:
            t = this.ask(f"time {args.rounds * args.steps}")["times"]
            print(f"step time {HERE}: best {min(t) * 1e3:.1f} ms  median {statistics.median(t) * 1e3:.1f} ms")
        elif args.losses:
            compare_losses(this, other, args.losses)
        else:
            compare_times(this, other, args.rounds, args.steps)
    finally:
        for w in (this, other):
            if w is not None:
                w.close()


if __name__ == "__main__":
    main()
