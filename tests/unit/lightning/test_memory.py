"""ReleaseHostMemory: freed heap pages go back to the OS, at the steps asked, with the resident set logged."""

import csv

import lightning as L
import pytest
from lightning.pytorch.demos.boring_classes import BoringModel

from topogpt.lightning import memory
from topogpt.lightning.memory import ReleaseHostMemory, release_host_memory, rss_mb


@pytest.mark.skipif(memory._libc() is None or rss_mb() is None, reason="needs glibc and /proc (Linux)")
def test_release_returns_a_fragmented_heap_to_the_os():
    blocks = [bytearray(100_000) for _ in range(2000)]  # 200 MB of heap blocks (below malloc's mmap threshold)
    for b in blocks:
        b[::4096] = b"\x01" * len(b[::4096])  # touch every page
    pin = bytearray(100_000)  # a live block above them: free() alone cannot shrink the heap past it
    del blocks
    held = rss_mb()
    assert release_host_memory()
    assert rss_mb() < held - 100  # the freed 200 MB (most of it) left the process
    del pin


def test_callback_releases_every_n_steps_and_after_validation(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(memory, "release_host_memory", lambda: calls.append(1) or True)
    cb = ReleaseHostMemory(every_n_steps=4)
    logger = L.pytorch.loggers.CSVLogger(tmp_path, name="csv", version=0)
    trainer = L.Trainer(max_steps=12, limit_train_batches=12, limit_val_batches=2, val_check_interval=6,
                        callbacks=[cb], logger=logger, enable_progress_bar=False, enable_checkpointing=False,
                        num_sanity_val_steps=0, accelerator="cpu")  # fmt: skip
    trainer.fit(BoringModel())
    assert len(calls) == 3 + 2  # steps 4, 8, 12 and the validations at steps 6 and 12
    with open(tmp_path / "csv" / "version_0" / "metrics.csv") as f:
        rows = [r for r in csv.DictReader(f) if r.get("host/rss_mb")]
    if rss_mb() is not None:
        assert len(rows) == 5 and all(float(r["host/rss_mb"]) > 10 for r in rows)
    with pytest.raises(ValueError, match="every_n_steps"):
        ReleaseHostMemory(every_n_steps=-1)


class _WorkerVal(BoringModel):
    """BoringModel validating through a loader with one worker process; records the trainer's children per step."""

    kids: list[int]

    def val_dataloader(self):
        from lightning.pytorch.demos.boring_classes import RandomDataset
        from torch.utils.data import DataLoader

        return DataLoader(RandomDataset(32, 8), batch_size=2, num_workers=1)

    def on_train_batch_start(self, batch, batch_idx):
        import psutil

        self.kids.append(len(psutil.Process().children(recursive=True)))


def test_validation_workers_end_with_the_validation():
    import psutil

    before = len(psutil.Process().children(recursive=True))  # others' (a W&B service of an earlier test)
    runs = {}
    for name, callbacks in (("lightning", []), ("ours", [ReleaseHostMemory(every_n_steps=0)])):
        model = _WorkerVal()
        model.kids = []
        trainer = L.Trainer(max_steps=9, limit_train_batches=9, limit_val_batches=2, val_check_interval=3,
                            callbacks=callbacks, logger=False, enable_progress_bar=False, enable_checkpointing=False,
                            accelerator="cpu")  # fmt: skip
        trainer.fit(model)
        runs[name] = model.kids
    assert max(runs["lightning"][4:]) >= before + 1  # Lightning alone keeps the last validation's worker
    assert max(runs["ours"]) == before  # ended with each validation (the sanity check's too)
