import os
from pathlib import Path
from typing import NoReturn

import numpy as np
import pytest

os.environ.setdefault("WANDB_MODE", "offline")

REQUIRE_DEVKIT = "TOPOGPT_REQUIRE_DEVKIT"

ROOT = Path(__file__).resolve().parents[1]


def devkit_missing(why: str) -> NoReturn:
    """The OpenLane-V2 devkit is not importable (why): skip the test, or fail it where TOPOGPT_REQUIRE_DEVKIT=1.

    CI (.ci/run) sets TOPOGPT_REQUIRE_DEVKIT=1, so the devkit exactness tests cannot skip there; a developer without
    the devkit gets a skip that says why.
    """
    if os.environ.get(REQUIRE_DEVKIT, "").strip() not in ("", "0"):
        pytest.fail(f"{REQUIRE_DEVKIT}=1, but {why}", pytrace=False)
    pytest.skip(why)


def pytest_configure(config):
    config.addinivalue_line(
        "markers", "devkit(why): needs the OpenLane-V2 devkit; why is None where it imported, else why not"
    )


def pytest_runtest_setup(item):
    """Tests marked `devkit(why)` with a reason skip or fail (`devkit_missing`) before any fixture is built."""
    mark = item.get_closest_marker("devkit")
    if mark is not None and mark.args and mark.args[0] is not None:
        devkit_missing(mark.args[0])


@pytest.fixture(name="devkit_missing")
def devkit_missing_fixture():
    """`devkit_missing`, for a test that finds the devkit missing in its body."""
    return devkit_missing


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
    from topogpt.data.maps.prepare import PrepareConfig, prepare
    from topogpt.data.maps.scenes import RetrievalConfig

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


@pytest.fixture(scope="session")
def carla_bounds(tmp_path_factory):
    """Town02 prepared through the shipped configs/prepare/carla.yaml (which keeps the lane boundaries), as
    its own validation split, with sparse poses."""
    from topogpt.data.maps.prepare import main as prepare_main

    out = tmp_path_factory.mktemp("carla_bounds")
    prepare_main(
        ["--config", str(ROOT / "configs/prepare/carla.yaml"), "--towns", "[Town02]", "--output_dir", str(out),
         "--splits", "{validation: [carla_Town02]}", "--scene.pose_spacing", "40", "--scene.min_pose_distance", "30",
         "--num_workers", "1", "--poses_per_unit", "16", "--chunk_size", "16"]
    )  # fmt: skip
    return out
