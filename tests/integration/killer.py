"""A callback that kills its own process with SIGKILL after a given optimizer step (the resume tests' kill -9)."""

import os
import signal

import lightning as L


class KillAt(L.Callback):
    """SIGKILL this process once `trainer.global_step` reaches `step` (checkpoint callbacks of that batch not run)."""

    def __init__(self, step: int) -> None:
        self.step = step

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:  # noqa: D102
        if trainer.global_step >= self.step:
            os.kill(os.getpid(), signal.SIGKILL)
