import os

import numpy as np
import pytest

os.environ.setdefault("WANDB_MODE", "offline")


@pytest.fixture(autouse=True)
def seed():
    """Deterministic numpy / torch RNGs for every test, one intra-op torch thread, default dtype restored.

    One thread: the tests' tiny models run faster that way on a shared 2-core machine (no spin-waits).
    """
    import torch

    np.random.seed(0)
    torch.manual_seed(0)
    dtype, threads = torch.get_default_dtype(), torch.get_num_threads()
    torch.set_num_threads(1)
    yield 0
    torch.set_num_threads(threads)
    torch.set_default_dtype(dtype)


@pytest.fixture(scope="session")
def carla_small(tmp_path_factory):
    """A small prepared CARLA dataset (Town01 train, Town06 highway, Town02 validation, sparse poses): its root.

    The split layout of `configs/prepare/carla.yaml`, so `CarlaDataModule`'s default splits find their folders.
    """
    from topogpt.data.prepare import PrepareConfig, prepare
    from topogpt.data.scenes import RetrievalConfig

    out = tmp_path_factory.mktemp("carla_small")
    prepare(
        PrepareConfig(
            source="carla",
            towns=["Town01", "Town02", "Town06"],
            output_dir=str(out),
            splits={"validation": ["carla_Town02"], "highway": ["carla_Town06"]},
            scene=RetrievalConfig(pose_spacing=20.0, min_pose_distance=15.0),
            num_workers=1,
            poses_per_unit=16,
            chunk_size=16,
        )
    )
    return out
