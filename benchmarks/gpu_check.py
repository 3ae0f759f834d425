"""GPU check: what the paper's sizes cost on one accelerator, in one table (under 10 minutes on one H100).

    python benchmarks/gpu_check.py                 # the paper's sizes, on the GPU (bf16 autocast)
    python benchmarks/gpu_check.py --tiny          # the same code at tiny sizes, on the CPU in seconds (CI runs it)
    python benchmarks/gpu_check.py --json out.json # also write the figures

Every model is built from the shipped run files through the CLI (`cli_main(..., run=False)`), so the check measures
what `python cli.py fit` would train; `--tiny` adds the rehearsal fragments (configs/rehearse/*.yaml) and a small
image scale, nothing else:

- pre-training: configs/pretrain/paper.yaml + S.yaml at the data config's per-GPU batch (configs/data/mixture.yaml:
  128 scenes, every sequence padded to the tokenizer's length as `pad_to_max_length` does), bf16 autocast on a GPU:
  `PretrainModule.losses` + backward + AdamW. Tokens/s counts every position the model runs (lane tokens, padded,
  plus the scene prefix); MFU = the step's FLOPs (forward + backward, `torch.utils.flop_counter`) per second over the
  device's peak (bf16 dense from `PEAK_TFLOPS` by device name, or `--peak-tflops`; on a CPU the measured fp32
  `torch.mm` peak); peak memory = `torch.cuda.max_memory_allocated` of the row (on a CPU the process's max RSS).
- fine-tuning: configs/finetune/openlanev2_A.yaml (ResNet-50, subset A's seven views at TopoNet's 0.5, batch 8 per
  GPU, N_flow = 6, LoRA) from a checkpoint of the S model above, with activation checkpointing on and off:
  `FinetuneModule.losses` + backward + AdamW; s/step and peak memory. The images are random (the cost does not depend
  on them); intrinsics and extrinsics are the subset-A rig's after TopoNet's image pipeline.
- decoding: constrained greedy decoding (the decoder of validation and `predict`: `topogpt.generate` with the lane
  grammar, the KV cache and the module's constraints) of a dense scene's prefix, 120 lanes (`LongScenes` keeps random
  weights from stopping early), B = 1 and B = 16, the S model; tokens/s counts the generated tokens.
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import sys
import tempfile
import time
import warnings
from contextlib import nullcontext
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_train import mm_peak  # noqa: E402 - the CPU's measured peak, as bench_train reports it

from topogpt.cli import cli_main  # noqa: E402
from topogpt.data.cameras.rig import camera_rig  # noqa: E402
from topogpt.data.openlanev2.datamodule import ImagePipeline  # noqa: E402
from topogpt.data.scene.examples import example_graphs  # noqa: E402
from topogpt.data.scene.lane_graph import LaneGraph  # noqa: E402
from topogpt.data.scene.raster import Rasterizer  # noqa: E402
from topogpt.generate import generate  # noqa: E402

PEAK_TFLOPS = {"H200": 989.4, "H100 SXM": 989.4, "H100 NVL": 835.0, "H100 PCIe": 756.0, "H100": 989.4,
               "A100": 312.0, "L40S": 362.0, "A10G": 125.0, "L4": 121.0}  # fmt: skip
"""Dense bf16 tensor-core TFLOP/s by device-name fragment (the first that matches, in this order)."""

CONFIGS = ROOT / "configs"
PRETRAIN = ["pretrain/base.yaml", "pretrain/paper.yaml", "pretrain/S.yaml", "trainer/gpu.yaml"]
FINETUNE = ["finetune/base.yaml", "finetune/openlanev2_A.yaml", "trainer/gpu.yaml"]
ONE_DEVICE = ["--trainer.devices=1", "--trainer.strategy=auto", "--trainer.logger=false", "--trainer.callbacks=[]",
              "--trainer.enable_progress_bar=false", "--trainer.precision=32-true"]  # fmt: skip
DECODE_LANES = 120


def _cli(args: list[str]) -> Any:
    """The run's model, data and trainer, instantiated by the CLI from its files (this script's own flags hidden)."""
    argv, sys.argv = sys.argv, sys.argv[:1]
    try:
        return cli_main(args, run=False)
    finally:
        sys.argv = argv


def _configs(files: list[str], tiny: bool, stage: str) -> list[str]:
    files = [*files, f"rehearse/{stage}.yaml"] if tiny else files
    return [a for f in files for a in ("--config", str(CONFIGS / f))]


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def _reset_memory(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats()


def _peak_memory(device: torch.device) -> str:
    if device.type == "cuda":
        return f"{torch.cuda.max_memory_allocated() / 2**30:.2f} GiB"
    return f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20:.2f} GiB RSS (process)"


def device_peak(device: torch.device, given: float | None) -> tuple[float, str]:
    """(peak FLOP/s, where it comes from)."""
    if given:
        return given * 1e12, "--peak-tflops"
    if device.type == "cuda":
        name = torch.cuda.get_device_name(device)
        for key, tflops in PEAK_TFLOPS.items():
            if all(part in name for part in key.split()):
                return tflops * 1e12, f"{key} bf16 dense"
        return float("nan"), f"unknown device {name!r}: give --peak-tflops"
    return mm_peak(device="cpu"), "measured fp32 torch.mm"


def _timed(fn, device: torch.device) -> float:
    _sync(device)
    t0 = time.perf_counter()
    fn()
    _sync(device)
    return time.perf_counter() - t0


def dense_scene(bev, n_lanes: int) -> LaneGraph:
    """The example scenes tiled over the BEV box, translated so they do not coincide: a scene of >= n lanes."""
    parts, i = [], 0
    scenes = example_graphs()
    xs = np.linspace(bev.x_range[0] * 0.6, bev.x_range[1] * 0.6, 4)
    ys = np.linspace(bev.y_range[0] * 0.6, bev.y_range[1] * 0.6, 3)
    while sum(g.num_lanes for g in parts) < n_lanes and i < 64:
        g = scenes[i % len(scenes)]
        parts.append(g.transform(0.3 * i, (float(xs[i % 4]), float(ys[(i // 4) % 3]))))
        i += 1
    u = LaneGraph.union([p.resample(parts[0].num_points) for p in parts])
    return LaneGraph(u.lanes, u.edges, name="dense").crop(bev.x_range, bev.y_range)


def _batch_of(scene: LaneGraph, module, b: int, device: torch.device) -> dict[str, torch.Tensor]:
    """B copies of a scene, tokenised (padded to the tokenizer's length) and rasterised."""
    tok = module.tokenizer
    ids, mask = tok.encode_batch([scene] * b, max_length=tok.max_length)
    raster = Rasterizer(module.bev)(scene.resample(tok.k))
    return {
        "tokens": torch.from_numpy(ids).to(device),
        "token_mask": torch.from_numpy(mask).to(device),
        "raster": torch.from_numpy(np.repeat(raster[None], b, 0)).to(device),
    }


def _train_rate(module, batch: dict[str, Any], device: torch.device, steps: int, autocast) -> tuple[float, float]:
    """(seconds per step, FLOPs per step) of losses + backward + AdamW over the trainable parameters."""
    opt = torch.optim.AdamW([p for p in module.parameters() if p.requires_grad], lr=1e-5)

    def step() -> None:
        with autocast():
            loss = module.losses(batch, train=True)["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    with FlopCounterMode(display=False) as counter, autocast():
        module.losses(batch, train=True)["loss"].backward()
    opt.zero_grad(set_to_none=True)
    step()  # warm-up
    _reset_memory(device)
    step()
    return min(_timed(step, device) for _ in range(steps)), float(counter.get_total_flops())


def pretrain_row(args, device, autocast, peak) -> tuple[list[tuple[str, str, str]], Any]:
    extra = [*ONE_DEVICE, f"--trainer.accelerator={device.type if device.type == 'cpu' else 'gpu'}"]
    cli = _cli([*_configs(PRETRAIN, args.tiny, "pretrain"), *extra])
    module = cli.model.to(device).train()
    b = args.batch or int(cli.datamodule.hparams.batch_size)
    scene = dense_scene(module.bev, 60)
    batch = _batch_of(scene, module, b, device)
    dt, flops = _train_rate(module, batch, device, args.steps, autocast)
    positions = b * (batch["tokens"].shape[1] - 1 + module.model_config.n_scene_tokens)
    n_scene = module.model_config.n_scene_tokens
    setting = f"{module.hparams.preset}, batch {b} x {batch['tokens'].shape[1]} tokens + {n_scene} scene"
    rows = [
        ("pre-training", setting, f"{positions / dt:,.0f} tokens/s ({dt * 1e3:.1f} ms/step)"),
        ("pre-training", "MFU", f"{100 * flops / dt / peak[0]:.1f} % of {peak[0] / 1e12:.1f} TFLOP/s ({peak[1]})"),
        ("pre-training", "peak memory", _peak_memory(device)),
    ]
    return rows, module


def finetune_rows(args, device, autocast, pretrained: Path) -> list[tuple[str, str, str]]:
    rows = []
    for checkpointing in (True, False):
        extra = [*ONE_DEVICE, f"--trainer.accelerator={device.type if device.type == 'cpu' else 'gpu'}",
                 f"--model.init_args.pretrained={pretrained}", "--model.init_args.bev_encoder.weights=null",
                 f"--model.init_args.bev_encoder.checkpoint={str(checkpointing).lower()}"]  # fmt: skip
        if args.tiny:
            extra.append("--data.init_args.image_scale=0.0625")
        _reset_memory(device)
        cli = _cli([*_configs(FINETUNE, args.tiny, "finetune"), *extra])
        module, dm = cli.model.to(device), cli.datamodule
        module.train()
        b, rig_scale = args.batch or int(dm.hparams.batch_size), float(dm.hparams.image_scale)
        scene = dense_scene(module.bev, 60)
        scene = scene.replace(z=np.full(scene.lanes.shape[:2], -0.33, np.float32))  # the height head's target
        batch = {**camera_batch(b, rig_scale, device), **_batch_of(scene, module, b, device), "graph": [scene] * b}
        try:
            dt, _ = _train_rate(module, batch, device, args.steps, autocast)
            figure = f"{dt:.3f} s/step, {_peak_memory(device)}"
        except torch.OutOfMemoryError:
            figure = f"out of memory ({_peak_memory(device)} at the failure)"
        depth = module.hparams.bev_encoder["depth"]
        hw = tuple(batch["images"].shape[-2:])
        views = f"{batch['images'].shape[1]} views {hw[0]}x{hw[1]} (scale {rig_scale})"
        flow = f"N_flow {module.hparams.adapter['steps']}"
        setting = f"ResNet-{depth}, {views}, batch {b}, {flow}, checkpointing {'on' if checkpointing else 'off'}"
        rows.append(("fine-tuning step", setting, figure))
        del module, cli
    return rows


def camera_batch(b: int, scale: float, device: torch.device) -> dict[str, torch.Tensor]:
    """Subset A's seven views after TopoNet's pipeline at `scale`: random pixels, the rig's K, extrinsics, sizes."""
    rig = camera_rig("openlanev2_A")
    blank = [np.zeros((int(h), int(w), 3), np.uint8) for h, w in rig.hw]
    canvas, k, hw = ImagePipeline(scale, crop_front=True)(blank, rig.intrinsics)
    images = torch.randint(0, 256, (b, *canvas.shape), dtype=torch.uint8)
    rep = lambda a, dt: torch.from_numpy(np.repeat(np.asarray(a, dt)[None], b, 0)).to(device)  # noqa: E731
    return {
        "images": images.to(device),
        "intrinsics": rep(k, np.float32),
        "cam_to_ego": rep(rig.cam_to_ego, np.float32),
        "image_hw": rep(hw, np.int64),
    }


class LongScenes:
    """The decoder with EOS below every other allowed token (a large negative logit, not -inf: the grammar still ends
    the sequence at the lane cap), so random weights decode all 120 lanes instead of stopping at their first, as a
    trained prior does on a dense scene. One write per step; the rest is the decoder itself."""

    def __init__(self, alst: torch.nn.Module, eos_id: int) -> None:
        self._alst, self._eos = alst, eos_id

    def __getattr__(self, name: str) -> Any:
        return getattr(self._alst, name)

    def prefill(self, *args: Any) -> torch.Tensor:
        return self._push(self._alst.prefill(*args))

    def decode_step(self, *args: Any) -> torch.Tensor:
        return self._push(self._alst.decode_step(*args))

    def _push(self, logits: torch.Tensor) -> torch.Tensor:
        logits[..., self._eos] = -1e4
        return logits


@torch.no_grad()
def decode_rows(module, device, autocast) -> list[tuple[str, str, str]]:
    module.eval()
    scene = dense_scene(module.bev, DECODE_LANES)
    raster = torch.from_numpy(Rasterizer(module.bev)(scene.resample(module.tokenizer.k))).to(device)
    rows = []
    for b in (1, 16):
        with autocast():
            prefix, grid = module.encoder(raster[None].expand(b, -1, -1, -1))
            decoder = LongScenes(module.alst, module.tokenizer.eos_id)
            args = (decoder, prefix, grid, module.tokenizer)
            kw = {"max_lanes": DECODE_LANES, "constraints": module.decode_constraints}
            generate(*args, **kw)  # warm-up
            _sync(device)
            t0 = time.perf_counter()
            out = generate(*args, **kw)
            _sync(device)
            dt = time.perf_counter() - t0
        tokens = int((out.ids[:, 1:] != module.tokenizer.pad_id).sum())  # generated: all but SOS and the padding
        lanes = float(out.num_lanes.float().mean())
        rows.append(("decoding", f"B = {b}, {lanes:.0f} lanes decoded per scene", f"{tokens / dt:,.0f} tokens/s"))
    return rows


def main(argv: list[str] | None = None) -> list[tuple[str, str, str]]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tiny", action="store_true", help="tiny sizes on the CPU (CI): the rehearsal fragments")
    ap.add_argument("--device", default=None, help="default: cuda where available (not with --tiny), else cpu")
    ap.add_argument("--steps", type=int, default=None, help="timed steps per row (best of; default 5, tiny 2)")
    ap.add_argument("--batch", type=int, default=None, help="override both rows' per-device batch (a shape check)")
    ap.add_argument("--peak-tflops", type=float, default=None, help="the device's peak, where its name is unknown")
    ap.add_argument("--json", default=None, help="write the table to this JSON file")
    args = ap.parse_args(argv)
    args.steps = args.steps or (2 if args.tiny else 5)
    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() and not args.tiny else "cpu"))
    warnings.filterwarnings("ignore", message=".*self.log.*")  # no Trainer attached to the modules here
    torch.manual_seed(0)
    bf16 = device.type == "cuda"

    def autocast():
        return torch.autocast("cuda", dtype=torch.bfloat16) if bf16 else nullcontext()

    peak = device_peak(device, args.peak_tflops)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU, {torch.get_num_threads()} threads"
    t0 = time.perf_counter()
    rows, module = pretrain_row(args, device, autocast, peak)
    rows += decode_rows(module, device, autocast)
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = Path(tmp) / "pretrained.ckpt"
        torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams)}, ckpt)
        del module
        rows += finetune_rows(args, device, autocast, ckpt)
    header = (f"gpu_check on {name}, torch {torch.__version__}, {'bf16 autocast' if bf16 else 'fp32'}"
              f"{', tiny sizes' if args.tiny else ''}; {time.perf_counter() - t0:.0f} s")  # fmt: skip
    print(header)
    print("| check | setting | figure |\n|---|---|---|")
    for row in rows:
        print("| " + " | ".join(row) + " |")
    if args.json:
        Path(args.json).write_text(json.dumps({"header": header, "rows": rows}, indent=1))
    if any(isinstance(v, float) and math.isnan(v) for v in peak):
        print(peak[1])
    return rows


if __name__ == "__main__":
    main()
