"""How much does a prior use its scene condition? Validation loss with the true raster, a raster of
another scene (shuffled within the batch) and the null condition, plus token accuracy per slot.

    python benchmarks/probe_conditioning.py --ckpt runs/topogpt/<run>/checkpoints/last.ckpt [--data_dir data/carla]

A prior that reads its raster has loss(true) well below loss(shuffled) and loss(null); one that
ignores it has the three equal. Token accuracy is split by slot: the 4 point tokens of a lane
(start, 2 control points, end) and SEP/EOS.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from topogpt.data.pipeline import ScenePipeline
from topogpt.data.raster import Rasterizer
from topogpt.tools.prior import load_prior, load_scenes


@torch.no_grad()
def probe(module, graphs, batch_size: int = 32, seed: int = 0) -> dict[str, float]:
    tok = module.tokenizer
    ras = Rasterizer(
        x_range=tok.x_range,
        y_range=tok.y_range,
        height=module.model_config.raster_size[0],
        width=module.model_config.raster_size[1],
    )
    pipe = ScenePipeline(tok, ras, keep_graphs=False)
    rng = np.random.default_rng(seed)
    sums = {"true": 0.0, "shuffled": 0.0, "null": 0.0}
    hits = np.zeros(5)
    counts = np.zeros(5)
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
                hit = (logits.argmax(-1) == target) & valid
                slot = (torch.arange(target.shape[1]) % 5)[None].expand_as(target)  # 0 = SEP/EOS slot
                for k in range(5):
                    m = valid & (slot == k)
                    hits[k] += float(hit[m].sum())
                    counts[k] += float(m.sum())
        n_tok += int(valid.sum())
    out = {f"loss_{k}": v / n_tok for k, v in sums.items()}
    names = ["sep_eos", "start", "ctrl1", "ctrl2", "end"]
    out.update({f"acc_{names[k]}": hits[k] / max(1, counts[k]) for k in range(5)})
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ckpt", required=True)
    p.add_argument("--data_dir", default="data/carla")
    p.add_argument("--split", default="validation")
    p.add_argument("--limit", type=int, default=320)
    a = p.parse_args()
    torch.set_num_threads(max(1, torch.get_num_threads()))
    module = load_prior(a.ckpt)
    scenes = [g for g in load_scenes(a.data_dir, a.split, None) if g.num_lanes]
    idx = np.linspace(0, len(scenes) - 1, min(a.limit, len(scenes))).astype(int)  # spread over the town
    out = probe(module, [scenes[i] for i in idx])
    print(f"{Path(a.ckpt).name}: {len(idx)} scenes of {a.data_dir}/{a.split}")
    for k, v in out.items():
        print(f"  {k:>14}: {v:.4f}")


if __name__ == "__main__":
    main()
