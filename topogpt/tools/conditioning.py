"""How much does a prior use its scene condition? (`python -m topogpt.tools.conditioning`)

    # a trained checkpoint on held-out scenes: loss with the true raster, another scene's raster
    # (shuffled within the batch) and the null condition, plus token accuracy per slot
    python -m topogpt.tools.conditioning checkpoint --ckpt runs/topogpt/<run>/checkpoints/last.ckpt

    # a fresh model trained from scratch on single random straight lanes (the raster alone fixes the
    # sequence), with model overrides: how fast does each model learn to read its raster?
    python -m topogpt.tools.conditioning synthetic --lr 1e-3 --point_heads n_embd=64

A prior that reads its raster has loss(true) well below loss(shuffled) and loss(null); one that
ignores it has the three equal. Token accuracy is split by slot: the SEP/EOS slot and the 4 point slots of a
lane, in sequence order (start, then the tokenizer's `point_order`). Prints numbers only; asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from topogpt.data.batches.pipeline import SampleBuilder
from topogpt.data.scene.bev import LANE_TOKENS, NUM_SPECIAL
from topogpt.data.scene.lane_graph import LaneGraph
from topogpt.tools.prior import load_prior, prior_scenes


@torch.no_grad()
def probe(module, graphs, batch_size: int = 32, seed: int = 0) -> dict[str, float]:
    tok = module.tokenizer
    pipe = SampleBuilder(tok, keep_graphs=False)
    rng = np.random.default_rng(seed)
    sums = {"true": 0.0, "shuffled": 0.0, "null": 0.0}
    hits = np.zeros(LANE_TOKENS)
    near = np.zeros(LANE_TOKENS)  # argmax within 2 m of the target point (point slots)
    counts = np.zeros(LANE_TOKENS)
    n_tok = 0
    for s in range(0, len(graphs), batch_size):
        b = pipe(graphs[s : s + batch_size], rng)
        tokens = torch.from_numpy(b["tokens"])
        raster = torch.from_numpy(b["raster"])
        target = tokens[:, 1:]
        valid = torch.from_numpy(b["token_mask"])[:, 1:] & (target != tok.pad_id)
        perm = torch.roll(torch.arange(len(tokens)), 1)
        for name, r, null in (
            ("true", raster, None),
            ("shuffled", raster[perm], None),
            ("null", raster, torch.ones(len(tokens), dtype=torch.bool)),
        ):
            logits = module(r, tokens[:, :-1], null)
            ce = F.cross_entropy(logits.transpose(1, 2).float(), target, reduction="none")
            sums[name] += float(ce[valid].sum())
            if name == "true":
                pred = logits.argmax(-1)
                hit = (pred == target) & valid
                slot = (torch.arange(target.shape[1]) % LANE_TOKENS)[None].expand_as(target)  # 0 = SEP/EOS slot
                both = valid & (pred >= NUM_SPECIAL) & (target >= NUM_SPECIAL)
                pp, tp = tok.bev.tokens_to_points(pred[both].numpy()), tok.bev.tokens_to_points(target[both].numpy())
                d = np.linalg.norm(pp - tp, axis=-1)  # metres between predicted and target bin centres
                for k in range(LANE_TOKENS):
                    m = valid & (slot == k)
                    hits[k] += float(hit[m].sum())
                    near[k] += float((d[slot[both].numpy() == k] <= 2.0).sum())
                    counts[k] += float(m.sum())
        n_tok += int(valid.sum())
    out = {f"loss_{k}": v / n_tok for k, v in sums.items()}
    names = ["sep_eos", "slot1", "slot2", "slot3", "slot4"]
    out.update({f"acc_{names[k]}": hits[k] / max(1, counts[k]) for k in range(LANE_TOKENS)})
    out.update({f"within2m_{names[k]}": near[k] / max(1, counts[k]) for k in range(1, LANE_TOKENS)})
    return out


def random_lanes(rng: np.random.Generator, n: int) -> list[LaneGraph]:
    """n scenes of one straight lane, 10-30 m long, anywhere in the BEV range, any heading."""
    out = []
    for _ in range(n):
        p0 = rng.uniform([-45, -28], [45, 28])
        a = rng.uniform(-np.pi, np.pi)
        p1 = np.clip(p0 + rng.uniform(10, 30) * np.array([np.cos(a), np.sin(a)]), [-51, -31], [51, 31])
        out.append(LaneGraph(np.linspace(p0, p1, 20)[None].astype(np.float32), np.zeros((0, 2), np.int64)))
    return out


def synthetic(steps: int, lr: float, batch_size: int, overrides: dict, point_heads: bool, seed: int = 0) -> None:
    """Train a fresh debug-sized prior on random single lanes; print val loss true vs shuffled raster."""
    from topogpt.lightning import PretrainModule

    torch.manual_seed(seed)
    kw = dict(n_layer=2, n_embd=64, n_head=4, encoder_channels=[16, 32, 64, 64, 128])
    kw.update(overrides)
    heads = {} if point_heads else None
    module = PretrainModule("topogpt-debug", kw, point_heads=heads, tokenizer=dict(max_lanes=4))
    pipe = SampleBuilder(module.tokenizer, keep_graphs=False)
    rng = np.random.default_rng(seed)

    def batch(n):
        b = pipe(random_lanes(rng, n), rng)
        return {k: torch.from_numpy(v) for k, v in b.items() if k != "skips"}

    opt = torch.optim.AdamW(module.parameters(), lr=lr)
    val = batch(128)
    shuffled = {**val, "raster": val["raster"].roll(1, 0)}
    print(f"synthetic single lanes, lr {lr}, batch {batch_size}, point heads {point_heads}, overrides {overrides}")
    t = time.perf_counter()
    for step in range(1, steps + 1):
        loss = module.losses(batch(batch_size))["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 100 == 0 or step == steps:
            with torch.no_grad():
                lt, ls = module.losses(val)["loss"].item(), module.losses(shuffled)["loss"].item()
            print(
                f"  step {step:4d}: train {loss.item():.3f}  val true raster {lt:.3f}  shuffled {ls:.3f}"
                f"  ({time.perf_counter() - t:.0f} s)",
                flush=True,
            )


def _value(v: str):
    low = v.lower()
    if low in ("true", "false"):
        return low == "true"
    try:
        return json.loads(v)
    except ValueError:
        return v


def main() -> None:
    """Command-line entry point."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    c = sub.add_parser("checkpoint", help="probe a trained checkpoint on held-out scenes")
    c.add_argument("--ckpt", required=True)
    c.add_argument("--data_dir", default=None, help="default: the dataset the checkpoint was trained on")
    c.add_argument("--split", default="validation")
    c.add_argument("--limit", type=int, default=320)
    s = sub.add_parser("synthetic", help="train a fresh model on random single lanes")
    s.add_argument("--steps", type=int, default=300)
    s.add_argument("--lr", type=float, default=1e-3)
    s.add_argument("--batch_size", type=int, default=32)
    s.add_argument("--point_heads", action="store_true", help="the ALSTWithPointHeads variant (default: the paper's)")
    s.add_argument("overrides", nargs="*", help="ModelConfig fields, key=value (JSON values)")
    a = p.parse_args()
    if a.command == "synthetic":
        torch.set_num_threads(1)
        overrides = {k: _value(v) for k, v in (o.split("=", 1) for o in a.overrides)}
        synthetic(a.steps, a.lr, a.batch_size, overrides, a.point_heads)
        return
    module = load_prior(a.ckpt)
    a.data_dir, scenes = prior_scenes(module, a.ckpt, a.data_dir, a.split, a.limit)
    out = probe(module, scenes)
    print(f"{Path(a.ckpt).name}: {len(scenes)} scenes of {a.data_dir}/{a.split}")
    for k, v in out.items():
        print(f"  {k:>14}: {v:.4f}")


if __name__ == "__main__":
    main()
