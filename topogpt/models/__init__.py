"""Pure nn.Module models (no Lightning imports): the scene encoder, the paper's ALST and its point-heads variant.

python -m topogpt.models        # parameter counts of the presets next to the paper's
"""

from __future__ import annotations

import torch

from topogpt.config import PAPER_PARAMETERS, ModelConfig, name_to_config
from topogpt.data.scene.bev import PAPER_BEV, BEVGrid
from topogpt.models.alst import ALST, apply_rope, build_mrope_cache, build_position_ids
from topogpt.models.point_heads import ALSTWithPointHeads, PointHeadsConfig
from topogpt.models.scene_encoder import SceneEncoder


def build_alst(config: ModelConfig, point_heads: PointHeadsConfig | None = None, bev: BEVGrid = PAPER_BEV) -> ALST:
    """The paper's ALST, or `ALSTWithPointHeads` when `point_heads` are configured (on the point grid of `bev`)."""
    return ALST(config) if point_heads is None else ALSTWithPointHeads(config, point_heads, bev)


def count_parameters(
    config: ModelConfig, point_heads: PointHeadsConfig | None = None, bev: BEVGrid = PAPER_BEV
) -> dict[str, int]:
    """Parameters of the scene encoder and ALST (embeddings and untied LM head included; no KV cache).

    Built on the meta device, so counting the L preset allocates nothing.
    """
    with torch.device("meta"):
        enc, alst = SceneEncoder(config), build_alst(config, point_heads, bev)
    e = sum(p.numel() for p in enc.parameters())
    a = sum(p.numel() for p in alst.parameters())
    emb = alst.wte.weight.numel() + alst.lm_head.weight.numel()
    return {"scene_encoder": e, "alst": a, "embeddings": emb, "total": e + a}


def print_parameter_counts() -> None:
    """Print every preset's parameter count (and the paper's, where it gives one)."""
    print(f"{'preset':<15} {'encoder':>9} {'ALST':>9} {'(emb+head)':>11} {'total':>9} {'paper':>7} {'diff':>7}")
    for name in name_to_config:
        c = count_parameters(ModelConfig.from_name(name))
        paper = PAPER_PARAMETERS.get(name)
        ref = f"{paper / 1e6:6.1f}M {100 * (c['total'] / paper - 1):+6.1f}%" if paper else ""
        print(
            f"{name:<15} {c['scene_encoder'] / 1e6:8.2f}M {c['alst'] / 1e6:8.2f}M {c['embeddings'] / 1e6:10.2f}M "
            f"{c['total'] / 1e6:8.2f}M {ref}"
        )


__all__ = [
    "ALST",
    "ALSTWithPointHeads",
    "ModelConfig",
    "PointHeadsConfig",
    "SceneEncoder",
    "apply_rope",
    "build_alst",
    "build_mrope_cache",
    "build_position_ids",
    "count_parameters",
    "print_parameter_counts",
]
