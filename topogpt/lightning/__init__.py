"""LightningModules (losses, logging, optimisation); layers live in `topogpt.models`."""

from topogpt.lightning.pretrain import PretrainModule, WarmupCosineLR, chamfer_precision_recall

__all__ = ["PretrainModule", "WarmupCosineLR", "chamfer_precision_recall"]
