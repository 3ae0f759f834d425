"""The learning-rate schedule of pre-training: linear warm-up, then cosine decay (stepped every optimizer step)."""

from __future__ import annotations

import math
from typing import Any

import torch
from torch.optim.lr_scheduler import LRScheduler


class WarmupCosineLR(LRScheduler):
    """Linear warm-up to the base LR, then cosine decay to `min_lr_ratio` * base at `max_steps` (per step).

    Args:
        optimizer: wrapped optimizer.
        warmup_steps: steps of linear warm-up.
        max_steps: end of the cosine; None = the run's length, `trainer.estimated_stepping_batches` (set by
            `PretrainModule` in `configure_optimizers`, also on resume; a run of unknown length is refused there).
        min_lr_ratio: final LR as a fraction of the base LR.
    """

    def __init__(
        self,
        optimizer: torch.optim.Optimizer,
        warmup_steps: int = 200,
        max_steps: int | None = None,
        min_lr_ratio: float = 0.1,
        last_epoch: int = -1,
    ) -> None:
        if warmup_steps < 0 or not 0.0 <= min_lr_ratio <= 1.0:
            raise ValueError(
                f"WarmupCosineLR: warmup_steps >= 0 and 0 <= min_lr_ratio <= 1, got {warmup_steps}, {min_lr_ratio}"
            )
        self.warmup_steps, self.max_steps, self.min_lr_ratio = int(warmup_steps), max_steps, float(min_lr_ratio)
        self.max_steps_from_trainer = False
        super().__init__(optimizer, last_epoch)

    def set_max_steps_from_trainer(self, max_steps: int) -> None:
        """Late-bound end of the cosine; it survives `load_state_dict`, so a resumed run that trains longer
        stretches the schedule to its own length (an identical run gets the identical schedule)."""
        self.max_steps, self.max_steps_from_trainer = int(max_steps), True

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        keep = (self.max_steps, True) if self.max_steps_from_trainer else None
        super().load_state_dict(state_dict)
        if keep is not None:
            self.max_steps, self.max_steps_from_trainer = keep

    def factor(self, step: int) -> float:
        """LR multiplier at optimizer step `step`."""
        if step < self.warmup_steps:
            return (step + 1) / self.warmup_steps
        if self.max_steps is None:
            return 1.0
        progress = min(1.0, (step - self.warmup_steps) / max(1, self.max_steps - self.warmup_steps))
        return self.min_lr_ratio + (1.0 - self.min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))

    def get_lr(self) -> list[float]:
        return [base * self.factor(self.last_epoch) for base in self.base_lrs]
