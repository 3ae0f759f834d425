"""The multi-node path on the CPU: `python cli.py fit` with 2 DDP ranks (gloo) trains, validates with metrics synced
across the ranks, checkpoints and resumes; the ranks read disjoint scenes that together cover the split each epoch,
over the CARLA shards and over the OpenLane-V2 layout (camera batches, two loader workers per rank)."""

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from topogpt.data.batches.dataset import LaneGraphDataset

ROOT = Path(__file__).resolve().parents[2]


def _fit(data_dir, out, epochs, extra=()):
    args = [
        "fit", "--config", str(ROOT / "configs/pretrain/base.yaml"), "--config", str(ROOT / "configs/debug/tiny.yaml"),
        *(() if data_dir is None else (f"--data.init_args.data_dir={data_dir}", "--data.init_args.prepare_config=null",
                                       "--data.init_args.train_split=train", "--data.init_args.val_subset=null")),
        "--trainer.fast_dev_run=false", f"--trainer.max_epochs={epochs}", "--trainer.limit_val_batches=2",
        "--trainer.accelerator=cpu", "--trainer.devices=2", "--trainer.strategy=ddp",
        f"--trainer.default_root_dir={out}", "--trainer.logger=false", "--trainer.enable_progress_bar=false",
        "--trainer.callbacks+=lightning.pytorch.callbacks.ModelCheckpoint", f"--trainer.callbacks.dirpath={out}/ckpt",
        "--trainer.callbacks.save_last=true",
        "--trainer.callbacks+=tests.integration.callbacks.RecordRank", f"--trainer.callbacks.out={out}/record",
        "--seed_everything=0", *extra,
    ]  # fmt: skip
    # PYTHONFAULTHANDLER: a run that hangs is aborted (SIGABRT to its process group: both ranks and their loader
    # workers) and every thread's stack is printed, so that the failure says where it waited
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "PYTHONFAULTHANDLER": "1"}
    proc = subprocess.Popen([sys.executable, str(ROOT / "cli.py"), *args], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, start_new_session=True)  # fmt: skip
    try:
        _, err = proc.communicate(timeout=600)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGABRT)
        _, err = proc.communicate(timeout=60)
        pytest.fail(f"the 2-rank fit hung for 600 s; its stacks:\n{err.decode(errors='replace')[-20000:]}")
    assert proc.returncode == 0, err.decode()[-3000:]
    return [json.loads((Path(out) / "record" / f"rank{r}.json").read_text()) for r in (0, 1)]


@pytest.mark.ddp
@pytest.mark.slow
def test_two_rank_ddp_fit_validates_synced_checkpoints_and_resumes(carla_small, tmp_path):
    split = [g.name for g in LaneGraphDataset(carla_small / "train")]
    ranks = _fit(carla_small, tmp_path, 2)
    assert [r["world_size"] for r in ranks] == [2, 2]
    for epoch in ("0", "1"):
        a, b = (r["scenes"][epoch] for r in ranks)
        assert len(set(a)) == len(a) and len(set(b)) == len(b)  # no scene twice on a rank in an epoch
        assert not set(a) & set(b)  # disjoint ranks
        assert set(a) | set(b) <= set(split)
        assert len(set(a) | set(b)) >= len(split) - 2 * 4  # the whole split, but for the last partial batches
    assert ranks[0]["scenes"]["0"] != ranks[0]["scenes"]["1"]  # reshuffled each epoch
    # validation: every rank logs the same (synced) numbers, for the loss and for the decoded lane metrics
    v0, v1 = (r["val"] for r in ranks)
    assert len(v0) == len(v1) == 2 and {"val/loss", "val/M-P", "val/M-R"} <= set(v0[0])
    for a, b in zip(v0, v1, strict=True):
        assert a == pytest.approx(b, rel=1e-6)
    steps = ranks[0]["step"]
    saved = torch.load(tmp_path / "ckpt" / "last.ckpt", map_location="cpu", weights_only=True)
    assert saved["global_step"] == steps and saved["epoch"] == 1
    resumed = _fit(carla_small, tmp_path, 3, [f"--ckpt_path={tmp_path}/ckpt/last.ckpt"])
    assert [r["step"] for r in resumed] == [steps * 3 // 2] * 2
    assert set(resumed[0]["scenes"]) == {"2"} and not set(resumed[0]["scenes"]["2"]) & set(resumed[1]["scenes"]["2"])


@pytest.mark.ddp
@pytest.mark.slow
def test_two_rank_ddp_fit_on_openlanev2_reads_disjoint_frames(carla_small, tmp_path):
    """A real 2-rank fit over the OpenLane-V2 DataModule (our export of 8 training frames, subset A), two loader
    workers per rank: each epoch the ranks read disjoint frames that together cover the split, and validate alike."""
    from topogpt.data.cameras.render import RenderConfig
    from topogpt.data.openlanev2.export import ExportConfig, export

    root = tmp_path / "olv2"
    export(ExportConfig(data_dir=str(carla_small), output_dir=str(root), subset="A", scale=0.125, limit=8,
                        frames_per_segment=4, render=RenderConfig(vehicles=(0, 0))))  # fmt: skip
    data = tmp_path / "olv2.yaml"
    data.write_text(
        "data:\n  class_path: topogpt.data.openlanev2.datamodule.OpenLaneV2DataModule\n  init_args:\n"
        f"    root: {root}\n    subset: A\n    image_scale: 1.0\n    batch_size: 1\n    num_workers: 2\n"
        "    tokenizer:\n      max_lanes: 60\n"
    )
    ranks = _fit(None, tmp_path / "run", 2, ["--config", str(data)])
    frames = {f"train/{p.parent.parent.name}/{p.stem}" for p in (root / "train").glob("*/info/*.json")}
    assert len(frames) == 8 and [r["world_size"] for r in ranks] == [2, 2]
    for epoch in ("0", "1"):
        a, b = (r["scenes"][epoch] for r in ranks)
        assert len(a) == len(b) == 4 and not set(a) & set(b) and set(a) | set(b) == frames
    assert ranks[0]["scenes"]["0"] != ranks[0]["scenes"]["1"]  # reshuffled each epoch
    for x, y in zip(ranks[0]["val"], ranks[1]["val"], strict=True):  # synced validation
        assert x == pytest.approx(y, rel=1e-6)
