"""The rehearsal tier's data, checkpoints and workspaces (tests/rehearsal/runs.py says what runs, and how).

Every run happens in a `Workspace`: a temporary directory made the working directory, whose `data/` and `runs/` hold
what the shipped configs name by relative path, linked to the session's fixtures:

- `data/av2`, `data/nuplan`, `data/waymo`: the paper's pre-training mixture (configs/data/mixture.yaml), prepared by
  the shipped configs/prepare/<source>.yaml from two logs / scenarios per source in the source's real format;
- `data/carla_half`: three CARLA towns (Town01 train, Town06 highway, Town02 validation) prepared by the shipped
  configs/prepare/carla.yaml at the main job's box, sparse poses; `data/carla`: the same towns at the paper's box;
- `data/openlanev2_carla_A` / `_B`: our OpenLane-V2 export of `data/carla_half` (configs/export/carla_A.yaml /
  carla_B.yaml as shipped, `--limit` frames per split, images at a quarter of their scale), and
  `data/OpenLane-V2`, the root the OpenLane-V2 run files read: the export of the workspace's subset;
- `runs/pretrain_main.ckpt`, `runs/pretrain_paper.ckpt`, `runs/pretrain_debug.ckpt`: the checkpoints the fine-tuning
  runs start from (the sweeps name the first two), made by rehearsing the main job, the paper's S pre-training and
  the debug run.

So no run needs a path override: the configs are used as shipped, plus the rehearsal fragment of their stage.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.integration.sources import prepare_sources
from tests.rehearsal.runs import CONFIGS, EXPORT_LIMIT, EXPORT_SCALE, Workspace, rehearse


@pytest.fixture(scope="session")
def mixture(tmp_path_factory) -> dict[str, Path]:
    return prepare_sources(tmp_path_factory.mktemp("mixture"))


@pytest.fixture(scope="session")
def carla_half(tmp_path_factory) -> Path:
    """Three CARLA towns through the shipped configs/prepare/carla.yaml, at the main job's box (the box and lane cap
    that CarlaDataModule gives it on first use), poses every 20 m."""
    return _prepare_carla(tmp_path_factory.mktemp("carla_half"), "[-26, 26]", "[-16, 16]")


@pytest.fixture(scope="session")
def carla_paper(tmp_path_factory) -> Path:
    """The same towns at the paper's box (configs/data/carla.yaml)."""
    return _prepare_carla(tmp_path_factory.mktemp("carla_paper"), "[-52, 52]", "[-32, 32]")


def _prepare_carla(out: Path, x_range: str, y_range: str) -> Path:
    from topogpt.data.maps.prepare import main as prepare_main

    prepare_main(
        ["--config", str(CONFIGS / "prepare" / "carla.yaml"), "--towns", "[Town01, Town02, Town06]",
         "--splits", "{validation: [carla_Town02], highway: [carla_Town06]}", "--output_dir", str(out),
         "--scene.x_range", x_range, "--scene.y_range", y_range, "--scene.max_lanes", "60",
         "--scene.pose_spacing", "20", "--scene.min_pose_distance", "15", "--num_workers", "1",
         "--poses_per_unit", "16", "--chunk_size", "16"]
    )  # fmt: skip
    return out


@pytest.fixture(scope="session")
def exports(carla_half, tmp_path_factory) -> dict[str, Path]:
    """Our OpenLane-V2 export of `carla_half`, subsets A and B, through the shipped configs/export/*.yaml."""
    from topogpt.data.openlanev2.export import main as export_main

    out = {}
    for subset in ("A", "B"):
        root = tmp_path_factory.mktemp(f"openlanev2_carla_{subset}")
        with Workspace(tmp_path_factory.mktemp("export_ws"), {"data/carla_half": carla_half}):
            export_main(["--config", str(CONFIGS / "export" / f"carla_{subset}.yaml"), "--output_dir", str(root),
                         "--limit", str(EXPORT_LIMIT), "--scale", str(EXPORT_SCALE)])  # fmt: skip
        out[subset] = root
    return out


@pytest.fixture(scope="session")
def data_links(mixture, carla_half, carla_paper, exports) -> dict[str, Path]:
    return {
        **{f"data/{source}": path for source, path in mixture.items()},
        "data/carla_half": carla_half,
        "data/carla": carla_paper,
        "data/openlanev2_carla_A": exports["A"],
        "data/openlanev2_carla_B": exports["B"],
    }


@pytest.fixture(scope="session")
def checkpoints(data_links, tmp_path_factory) -> dict[str, Path]:
    """The rehearsed main job's and paper S pre-training's last checkpoints (what the fine-tuning runs start from)."""
    out = {}
    # the debug run writes no checkpoint under fast_dev_run; the fine-tuning debug run needs one of its model
    for name, run, extra in (("main", "pretrain:main_job", ()), ("paper", "pretrain:S", ()),
                             ("debug", "pretrain:debug", ("--trainer.fast_dev_run=false",))):  # fmt: skip
        ws = Workspace(tmp_path_factory.mktemp(f"pretrain_{name}"), data_links)
        with ws:
            rehearse(run, extra=extra)
        out[name] = ws.newest_checkpoint()
    return out


@pytest.fixture
def workspace(data_links, checkpoints, tmp_path):
    """A fresh workspace for subset A's OpenLane-V2 root; `workspace_for("B")` for subset B's."""

    def make(subset: str = "A") -> Workspace:
        links = {**data_links, "data/OpenLane-V2": data_links[f"data/openlanev2_carla_{subset}"]}
        links |= {f"runs/pretrain_{name}.ckpt": path for name, path in checkpoints.items()}
        return Workspace(tmp_path / f"ws_{subset}", links)

    return make
