"""Pure nn.Module models (no Lightning imports): scene encoder and ALST."""

from topogpt.config import ModelConfig
from topogpt.models.alst import ALST, apply_rope, build_mrope_cache, build_position_ids
from topogpt.models.scene_encoder import SceneEncoder


def count_parameters(config: ModelConfig) -> dict[str, int]:
    """Parameters of the scene encoder and ALST (embeddings and untied LM head included; no KV cache).

    Built on the meta device, so counting the L preset allocates nothing.
    """
    import torch

    with torch.device("meta"):
        enc, alst = SceneEncoder(config), ALST(config)
    e = sum(p.numel() for p in enc.parameters())
    a = sum(p.numel() for p in alst.parameters())
    emb = alst.wte.weight.numel() + alst.lm_head.weight.numel()
    return {"scene_encoder": e, "alst": a, "embeddings": emb, "total": e + a}


__all__ = [
    "ALST",
    "ModelConfig",
    "SceneEncoder",
    "apply_rope",
    "build_mrope_cache",
    "build_position_ids",
    "count_parameters",
]
