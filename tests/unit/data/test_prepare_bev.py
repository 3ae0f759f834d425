"""prepare takes the BEV grid as an object (`main(args, bev=...)`, `RetrievalConfig.bev`), not as argv strings."""

from __future__ import annotations

import json

import pytest

from tests.unit.data.sources.map_fixtures import chain_map, write_lanelet2_osm
from topogpt.data.batches.dataset import LaneGraphDataset
from topogpt.data.maps.prepare import main, parse_config
from topogpt.data.maps.scenes import RetrievalConfig
from topogpt.data.scene.bev import PAPER_BEV, BEVGrid

HALF = BEVGrid(x_range=(-26.0, 26.0), y_range=(-16.0, 16.0), raster_size=(80, 128))


def test_retrieval_config_holds_the_grid_and_stores_its_box():
    cfg = RetrievalConfig(bev=HALF, max_lanes=60)
    assert cfg.bev is HALF and (cfg.x_range, cfg.y_range) == (HALF.x_range, HALF.y_range)
    assert RetrievalConfig().bev == PAPER_BEV
    d = cfg.to_dict()  # stats.json `config.scene` and the work fingerprint: the keys a dataset was always described by
    assert list(d)[:3] == ["x_range", "y_range", "k"] and "bev" not in d
    assert (d["x_range"], d["y_range"], d["max_lanes"]) == ([-26.0, 26.0], [-16.0, 16.0], 60)
    back = RetrievalConfig.from_dict(json.loads(json.dumps(d)))
    assert back.to_dict() == d and (back.bev.x_range, back.bev.y_range) == (HALF.x_range, HALF.y_range)
    assert RetrievalConfig(bev={"x_range": [-10, 10], "y_range": [-5, 5]}).bev == BEVGrid((-10, 10), (-5, 5))


@pytest.mark.parametrize(
    "box",
    [
        ["--scene.bev.x_range", "[-26, 26]", "--scene.bev.y_range", "[-16, 16]"],
        ["--scene.x_range", "[-26, 26]", "--scene.y_range=[-16, 16]"],  # the flags of before, still understood
    ],
    ids=["scene.bev", "old flags"],
)
def test_the_box_on_the_command_line(box):
    cfg = parse_config(["--config", "configs/prepare/carla.yaml", *box])
    assert (cfg.scene.bev.x_range, cfg.scene.bev.y_range) == (HALF.x_range, HALF.y_range)


def test_a_grid_object_wins_over_the_config():
    cfg = parse_config(["--config", "configs/prepare/carla.yaml", "--scene.max_lanes", "60"], bev=HALF)
    assert cfg.scene.bev is HALF and cfg.scene.max_lanes == 60 and cfg.scene.with_boundaries  # the YAML's own keys


def test_main_cuts_at_the_grid_it_is_given(tmp_path):
    osm = write_lanelet2_osm(tmp_path / "maps" / "chain.osm", chain_map())
    out = tmp_path / "out"
    args = ["--source", "lanelet2", "--paths", json.dumps([str(osm)]), "--splits", "{}", "--output_dir", str(out)]
    args += ["--num_workers", "1", "--scene.pose_spacing", "10", "--scene.min_pose_distance", "10"]
    stats = main(args, bev=HALF)
    scene = json.loads((out / "stats.json").read_text())["config"]["scene"]
    assert (scene["x_range"], scene["y_range"]) == ([-26.0, 26.0], [-16.0, 16.0]) and stats["scenes"] > 0
    assert len(LaneGraphDataset(out / "train", bev=HALF)) == stats["scenes"]  # read for the same grid
    with pytest.raises(ValueError, match=r"stats.json config.scene x_range=\[-26.0, 26.0\]"):
        LaneGraphDataset(out / "train", bev=PAPER_BEV)
    assert main(args, bev=HALF)["scenes"] == stats["scenes"]  # a rerun with the same grid resumes
    with pytest.raises(ValueError, match=r"other settings \(changed: \['scene'\]\)"):
        main(args, bev=PAPER_BEV)
