"""Fine-tuning's flow target is clean by construction: for every shipped fine-tuning run, a training batch's `raster`
equals the GT raster of its (augmented) lanes, with the data's condition degradation as shipped and switched on
(the DataModules' default): degradation writes `condition`, which the FinetuneModule never reads."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import yaml

from tests.rehearsal.runs import ROOT, RUNS
from topogpt.cli import cli_main
from topogpt.data.batches.augment import ConditionDegradation
from topogpt.data.scene.lane_graph import LaneGraph
from topogpt.data.scene.raster import Rasterizer

FINETUNE = [name for name in RUNS if name.startswith("finetune:")]


@pytest.mark.slow
@pytest.mark.parametrize("name", FINETUNE)
def test_a_training_batch_raster_is_the_gt_raster(name, workspace):
    run = RUNS[name]
    with workspace(run.subset):
        cli = cli_main(run.argv()[1:], run=False)  # the run's model, data and trainer, instantiated
        dm = cli.datamodule
        dm.prepare_data()
        dm.setup("fit")
        if name == "finetune:carla_tiny":  # its data is configs/data/carla_half_cameras.yaml: rendered rig A, no C.D.
            shipped = yaml.safe_load((ROOT / "configs/data/carla_half_cameras.yaml").read_text())["init_args"]
            assert dm.sensors.cfg.rig == shipped["sensors"]["rig"] and dm.hparams.degradation is None
        builder = dm.train_collate.builder
        builder.keep_graphs = True  # the augmented target graphs ride along, to draw their raster
        for degradation in (builder.degradation, ConditionDegradation(p_null=0.5, max_drop_rate=0.9)):
            builder.degradation = degradation
            torch.manual_seed(0)
            batch = next(iter(dm.train_dataloader()))
            graphs = batch["graph"]
            assert len(graphs) == batch["raster"].shape[0] and sum(g.num_lanes for g in graphs) > 0
            gt = Rasterizer(dm.bev).union(LaneGraph.union(graphs), len(graphs))
            assert np.array_equal(batch["raster"].numpy(), gt), (name, degradation)
            if degradation is not None:  # it did degrade: into `condition`, never into `raster`
                assert not np.array_equal(batch["condition"].numpy(), gt)
            else:
                assert "condition" not in batch
        out = cli.model.losses({**batch, "condition": torch.zeros_like(batch["raster"])})
        assert torch.isfinite(out["loss"])
