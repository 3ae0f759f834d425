"""LoRA on ALST through `peft` (TopoGPT fine-tuning): W' = W + (alpha / r) B A on the chosen linears, B zero at
start, so the adapted model begins exactly equal to the pre-trained one.

    alst = add_lora(alst, LoraConfig(rank=16, alpha=32))   # the base frozen, only lora_A / lora_B train

Targets are matched by `peft` as exact names or dotted suffixes of module names: the defaults are every block's
attention (`attn.qkv`, the fused Q/K/V projection, one LoRA pair for all three, and `attn.proj`) and SwiGLU MLP
(`mlp.fc_1`, `mlp.fc_2`, `mlp.proj`); the token embedding, the LM head and the point heads stay frozen (the
vocabulary is unchanged). `peft.inject_adapter_in_model` wraps each target in a `lora.Linear` whose frozen weight
moves to `<name>.base_layer.weight`: load pre-trained weights before adding LoRA.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch.nn as nn

#: ALST linears that take LoRA by default (attention and MLP of every block).
LORA_TARGETS = ("attn.qkv", "attn.proj", "mlp.fc_1", "mlp.fc_2", "mlp.proj")


@dataclass(frozen=True)
class LoraConfig:
    """LoRA of the fine-tuning scheme `lora`.

    Args:
        rank: r of the low-rank update.
        alpha: scale numerator (the update is alpha / r * B A).
        dropout: dropout on the LoRA branch's input.
        target_modules: module names or dotted suffixes (`LORA_TARGETS` by default).
    """

    rank: int = 16
    alpha: float = 32.0
    dropout: float = 0.0
    target_modules: tuple[str, ...] = LORA_TARGETS

    def __post_init__(self) -> None:
        if self.rank < 1 or not self.alpha > 0 or not 0.0 <= self.dropout < 1.0:
            raise ValueError(
                f"LoraConfig: need rank >= 1, alpha > 0, 0 <= dropout < 1; got rank={self.rank}, "
                f"alpha={self.alpha}, dropout={self.dropout}"
            )
        object.__setattr__(self, "target_modules", tuple(self.target_modules))
        if not self.target_modules:
            raise ValueError("LoraConfig: target_modules is empty")


def add_lora(model: nn.Module, settings: LoraConfig) -> nn.Module:
    """Inject LoRA into `model` in place (and return it): every parameter but the adapters' is frozen.

    Raises:
        ValueError: a target that names no linear of the model (with the model's linear names).
    """
    from peft import LoraConfig, inject_adapter_in_model

    linears = [n for n, m in model.named_modules() if isinstance(m, nn.Linear)]
    for t in settings.target_modules:
        if not any(n == t or n.endswith("." + t) for n in linears):
            raise ValueError(
                f"LoraConfig.target_modules: {t!r} names no linear layer of {type(model).__name__}; "
                f"its linears end in {sorted({'.'.join(n.split('.')[-2:]) for n in linears})}"
            )
    config = LoraConfig(
        r=settings.rank,
        lora_alpha=settings.alpha,
        lora_dropout=settings.dropout,
        target_modules=list(settings.target_modules),
    )
    model = inject_adapter_in_model(config, model)
    for name, p in model.named_parameters():
        p.requires_grad_("lora_" in name)
    return model


def lora_parameters(model: nn.Module) -> dict[str, int]:
    """{'lora': adapter parameters, 'base': frozen ones} of a model with LoRA."""
    lora = sum(p.numel() for n, p in model.named_parameters() if "lora_" in n)
    return {"lora": lora, "base": sum(p.numel() for p in model.parameters()) - lora}
