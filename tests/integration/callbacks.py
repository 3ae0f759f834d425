"""Callbacks the CLI tests add by class path: a kill -9 at a given step, and a per-rank record of a run."""

import json
import os
import signal
from pathlib import Path

import lightning as L


class KillAt(L.Callback):
    """SIGKILL this process once `trainer.global_step` reaches `step` (checkpoint callbacks of that batch not run)."""

    def __init__(self, step: int) -> None:
        self.step = step

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:  # noqa: D102
        if trainer.global_step >= self.step:
            os.kill(os.getpid(), signal.SIGKILL)


class RecordRank(L.Callback):
    """Write `<out>/rank<global rank>.json`: the scene ids of every training batch by epoch, and the validation
    metrics this rank logged at every validation (what a DDP test compares across ranks)."""

    def __init__(self, out: str) -> None:
        self.out = out
        self.scenes: dict[int, list[str]] = {}
        self.val: list[dict[str, float]] = []

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:  # noqa: D102
        self.scenes.setdefault(trainer.current_epoch, []).extend(batch["scene_id"])

    def on_validation_end(self, trainer, pl_module) -> None:  # noqa: D102
        if not trainer.sanity_checking:
            m = trainer.callback_metrics
            self.val.append({k: float(v) for k, v in m.items() if k.startswith("val/")})

    def on_train_end(self, trainer, pl_module) -> None:  # noqa: D102
        rec = {"world_size": trainer.world_size, "scenes": self.scenes, "val": self.val, "step": trainer.global_step}
        Path(self.out).mkdir(parents=True, exist_ok=True)
        (Path(self.out) / f"rank{trainer.global_rank}.json").write_text(json.dumps(rec))
