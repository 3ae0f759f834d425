"""LightningModules (steps, logging, optimisation); layers live in `topogpt.models`, losses in `topogpt.losses`."""

from topogpt.lightning.pretrain import PretrainModule
from topogpt.lightning.schedule import WarmupCosineLR

__all__ = ["PretrainModule", "WarmupCosineLR"]
