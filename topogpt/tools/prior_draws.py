"""Generation from a prior's conditions, for `python -m topogpt.tools.prior`: rasters of kept lanes (or the null
condition) -> greedy or sampled LaneGraphs, in batches, with a seeded RNG; the degradation masks of the rasters.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

import numpy as np
import torch
from tqdm import tqdm

from topogpt.data.scene.lane_graph import LaneGraph
from topogpt.data.scene.raster import Rasterizer


def degrade(graphs: Sequence[LaneGraph], drop: float, seed: int) -> list[np.ndarray]:
    """Per scene, a (M,) bool mask of the lanes kept in the raster: exactly round((1 - drop) * M) lanes."""
    rng = np.random.default_rng(seed)
    masks = []
    for g in graphs:
        keep = np.zeros(g.num_lanes, bool)
        keep[rng.permutation(g.num_lanes)[: int(round((1.0 - drop) * g.num_lanes))]] = True
        masks.append(keep)
    return masks


def module_rasterizer(module) -> Rasterizer:
    """The rasterizer a prior was trained with: its BEV grid's."""
    return Rasterizer(module.bev)


@torch.no_grad()
def reconstruct(
    module,
    graphs: Sequence[LaneGraph],
    keeps: Sequence[np.ndarray] | None,
    null: bool = False,
    temperature: float = 0.0,
    top_k: int | None = None,
    generator: torch.Generator | None = None,
) -> list[LaneGraph]:
    """Generation from the rasters of the kept lanes (or the null condition): greedy at temperature 0 (default),
    else sampled (`topogpt.generate.select_tokens`: logits / temperature, the `top_k` most likely allowed ids)."""
    ras = module_rasterizer(module)
    cond = [g.subset(k) for g, k in zip(graphs, keeps, strict=False)] if keeps is not None else list(graphs)
    raster = torch.from_numpy(ras.batch(cond)).to(module.device)
    nc = torch.full((len(graphs),), bool(null), dtype=torch.bool, device=module.device)
    if temperature <= 0:
        return module.generate_graphs(raster, nc)
    return module.generate_graphs(raster, nc, temperature, top_k, generator)


def sampler(module, seed: int) -> torch.Generator:
    """The seeded RNG of a prior's sampling, on its device."""
    return torch.Generator(device=module.device).manual_seed(int(seed))


@torch.no_grad()
def draw(
    module,
    graphs: Sequence[LaneGraph],
    keeps: Sequence[np.ndarray] | None,
    num_samples: int,
    null: bool = False,
    temperature: float = 1.0,
    top_k: int | None = None,
    generator: torch.Generator | None = None,
    desc: str = "sampling",
) -> list[list[LaneGraph]]:
    """`num_samples` draws per scene from its condition (`reconstruct`): [scene][draw], in batches of 32 rows."""
    if num_samples < 1:
        raise ValueError(f"prior: num_samples must be >= 1, got {num_samples}")
    rows = [(g, None if keeps is None else keeps[i]) for i, g in enumerate(graphs) for _ in range(num_samples)]
    out: list[LaneGraph] = []
    for s in tqdm(range(0, len(rows), 32), desc=desc, leave=False, disable=not sys.stderr.isatty()):
        chunk = rows[s : s + 32]
        k = None if keeps is None else [c[1] for c in chunk]
        out += reconstruct(module, [c[0] for c in chunk], k, null, temperature, top_k, generator)
    return [out[i : i + num_samples] for i in range(0, len(out), num_samples)]


@torch.no_grad()
def unconditional(
    module, num: int, temperature: float = 1.0, top_k: int | None = None, generator: torch.Generator | None = None
) -> list[LaneGraph]:
    """`num` samples from the null condition (the encoder's learned null tokens, no raster)."""
    empty = LaneGraph(lanes=np.zeros((0, 2, 2), np.float32), edges=np.zeros((0, 2), np.int64), name="null")
    draws = draw(module, [empty], None, num, True, temperature, top_k, generator, desc="unconditional")
    return [g for row in draws for g in row]
