"""`python -m topogpt.tools.show`: camera pictures of a run's DataModule with its rendered cameras."""

from __future__ import annotations

import cv2
import pytest

from tests.configs.test_configs_parse import BASE, CONFIGS
from topogpt.tools import show

TINY = CONFIGS / "debug" / "tiny.yaml"


def _args(carla_small, tmp_path, *extra):
    return [
        "--config", str(BASE), "--config", str(TINY),
        f"--data.init_args.data_dir={carla_small}", "--data.init_args.prepare_config=null",
        f"--trainer.default_root_dir={tmp_path}", "--out", str(tmp_path / "pics"), *extra,
    ]  # fmt: skip


@pytest.mark.parametrize("split", ["validation", "train"])
def test_show_writes_one_mosaic_per_scene(carla_small, tmp_path, split):
    paths = show.main(
        _args(carla_small, tmp_path, "--data.init_args.sensors.rig=openlanev2_B", "--data.init_args.sensors.scale=0.1",
              "--split", split, "--count", "2")
    )  # fmt: skip
    assert len(paths) == 2 and all(p.exists() for p in paths)
    pic = cv2.imread(str(paths[0]))
    assert pic.shape == (3 * 96, 3 * 160, 3)
    green = (pic[..., 1] > 200) & (pic[..., 2] < 100) & (pic[..., 0] < 100)  # BGR: projected GT lanes
    assert green.sum() > 100


def test_show_without_cameras_says_how_to_turn_them_on(carla_small, tmp_path):
    with pytest.raises(SystemExit, match="sensors.rig"):
        show.main(_args(carla_small, tmp_path))
