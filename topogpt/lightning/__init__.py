"""LightningModules (losses, logging, optimisation); layers live in `topogpt.models`."""

from topogpt.lightning.pretrain import PretrainModule, WarmupCosineLR

__all__ = ["PretrainModule", "WarmupCosineLR"]
