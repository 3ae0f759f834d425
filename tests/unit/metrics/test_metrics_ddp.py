"""2-process CPU (gloo) DDP: the metric classes give the numbers of one process, uneven frames per rank."""

from __future__ import annotations

import os
import socket

import metric_frames
import numpy as np
import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from topogpt.metrics import LaneLevelMetrics, PointLevelMetrics

N_FRAMES = 7
SPLIT = 4  # rank 0 gets 4 frames, rank 1 gets 3


def _frames():
    pairs = metric_frames.make_pairs(seed=11, n=N_FRAMES)
    rng = np.random.default_rng(5)
    preds = [metric_frames.to_graph(pl, pt, scores=rng.random(len(pl))) for _, _, pl, pt in pairs]
    targets = [metric_frames.to_graph(gl, gt) for gl, gt, _, _ in pairs]
    return preds, targets


def _metrics():
    return {
        "free": LaneLevelMetrics(scored=False),
        "scored": LaneLevelMetrics(scored=True),
        "point": PointLevelMetrics(),
    }


def _scalars(out):
    return {k: v.numpy().tolist() for k, v in out.items()}


def _worker(rank, world, port, path):
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    dist.init_process_group("gloo", rank=rank, world_size=world)
    try:
        preds, targets = _frames()
        mine = slice(0, SPLIT) if rank == 0 else slice(SPLIT, N_FRAMES)
        results = {}
        for name, m in _metrics().items():
            for p, t in zip(preds[mine], targets[mine], strict=False):  # one frame per update, as a validation loop
                m.update([p], [t])
            results[name] = _scalars(m.compute())
        if rank == 0:
            torch.save(results, path)
    finally:
        dist.destroy_process_group()


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.ddp
def test_two_rank_gloo_equals_one_process(tmp_path):
    path = str(tmp_path / "ddp.pt")
    # fork: the children inherit the imported stack (spawn would re-import torch for ~5 s each)
    mp.start_processes(_worker, args=(2, _free_port(), path), nprocs=2, join=True, start_method="fork")
    got = torch.load(path)
    preds, targets = _frames()
    for name, m in _metrics().items():
        m.update(preds, targets)
        want = _scalars(m.compute())
        assert set(got[name]) == set(want)
        for k in want:
            np.testing.assert_allclose(got[name][k], want[k], atol=1e-12, err_msg=f"{name} {k}")
