"""Host memory of long runs: hand the heap pages that PyTorch freed back to the operating system.

A CPU tensor's memory comes from glibc's malloc. Freed blocks stay in the process (malloc keeps them for reuse),
and blocks of many sizes (batches padded to their longest sequence, KV caches of greedy decoding at every
validation, bf16 copies of the weights under autocast) fragment the heap, so the resident set of a long run climbs
although its live tensors do not: in the main job, `malloc_trim(0)` after a validation hands back about 0.5 GB of a
1.45 GB trainer at once (docs/results.md, "Memory of long runs"). `ReleaseHostMemory` calls it every
`every_n_steps` training steps and after every validation, and logs the trainer's resident set (`host/rss_mb`); it
also ends the validation loader's workers when a validation ends (Lightning keeps them alive until the next one).
Off glibc (macOS, musl) it only logs.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
from functools import cache

import lightning as L


@cache
def _libc() -> ctypes.CDLL | None:
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name) if name else None
    except OSError:
        return None
    return libc if libc is not None and hasattr(libc, "malloc_trim") else None


def release_host_memory() -> bool:
    """Return the free heap pages of this process to the OS (glibc `malloc_trim(0)`); False where unavailable."""
    libc = _libc()
    if libc is None:
        return False
    libc.malloc_trim(0)
    return True


def rss_mb() -> float | None:
    """Resident set size of this process in MiB (Linux `/proc/self/statm`; None elsewhere)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return None


class ReleaseHostMemory(L.Callback):
    """Release freed host memory every `every_n_steps` optimizer steps and after each validation; log `host/rss_mb`.

    Args:
        every_n_steps: training steps between releases (0: only after validations).
        log_rss: log the trainer's resident set (MiB) at each release.
    """

    def __init__(self, every_n_steps: int = 100, log_rss: bool = True) -> None:
        if every_n_steps < 0:
            raise ValueError(f"ReleaseHostMemory: every_n_steps must be >= 0, got {every_n_steps}")
        self.every_n_steps, self.log_rss = every_n_steps, log_rss

    def _release(self, pl_module: L.LightningModule) -> None:
        release_host_memory()
        rss = rss_mb() if self.log_rss else None
        trainer = pl_module._trainer
        if rss is not None and trainer is not None and trainer.is_global_zero:
            for logger in trainer.loggers:
                logger.log_metrics({"host/rss_mb": rss}, step=trainer.global_step)

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:  # noqa: D102
        n = self.every_n_steps
        if n and trainer.global_step % n == 0:
            self._release(pl_module)

    def on_validation_end(self, trainer, pl_module) -> None:  # noqa: D102
        end_validation_workers(trainer)
        if not trainer.sanity_checking:
            self._release(pl_module)


def end_validation_workers(trainer: L.Trainer) -> bool:
    """End the validation loader's worker processes now (True if there was an iterator to end).

    Lightning keeps the iterator of the last validation, and with it the loader's workers (not persistent, each a fork
    of the trainer), until the next validation replaces it: a second worker set held through all the training between
    two validations. The loader itself stays, so the next validation starts its workers as it would anyway.
    """
    loop = getattr(getattr(getattr(trainer, "fit_loop", None), "epoch_loop", None), "val_loop", None)
    fetcher = getattr(loop, "_data_fetcher", None)
    if fetcher is None or trainer.state.fn != "fit":
        return False
    fetcher.teardown()
    loop._data_fetcher = None
    return True
