"""`SubmissionWriter`: `python cli.py predict` -> one OpenLane-V2 submission file (`topogpt.data.openlanev2.format`).

    python cli.py predict --config configs/finetune/base.yaml --config configs/finetune/carla_tiny.yaml \
        --config configs/finetune/predict_carla_A.yaml --ckpt_path <fine-tuning run>/checkpoints/last.ckpt

The predict loop's LaneGraphs (`FinetuneModule.predict_step`, named by frame token) are gathered from every rank
and rank 0 writes `output` (a pickle), ready for `python -m topogpt.evaluate --gt ... --pred <output>` and for the
devkit.
"""

from __future__ import annotations

import logging
from typing import Any

import lightning as L
import torch.distributed as dist
from lightning.pytorch.callbacks import BasePredictionWriter

from topogpt.data.openlanev2.format import submission, write_submission

log = logging.getLogger(__name__)


class SubmissionWriter(BasePredictionWriter):
    """Write the predictions of a `predict` run as an OpenLane-V2 submission.

    Args:
        output: the submission file (.pkl).
        method: its `method` name.
        num_points: points per lane (the devkit's 11).
    """

    def __init__(self, output: str = "runs/submission.pkl", method: str = "topogpt", num_points: int = 11) -> None:
        super().__init__(write_interval="epoch")
        self.output, self.method, self.num_points = output, method, num_points

    def write_on_epoch_end(
        self, trainer: L.Trainer, pl_module: L.LightningModule, predictions: Any, batch_indices: Any
    ) -> None:  # noqa: D102
        loaders = (
            predictions
            if predictions
            and isinstance(predictions[0], list)
            and predictions[0]
            and isinstance(predictions[0][0], list)
            else [predictions]
        )
        graphs = [g for loader in loaders for batch in loader for g in batch]
        if dist.is_available() and dist.is_initialized() and trainer.world_size > 1:
            gathered: list[Any] = [None] * trainer.world_size
            dist.all_gather_object(gathered, graphs)
            graphs = [g for part in gathered for g in part]
            seen: dict[str, Any] = {}
            for g in graphs:  # a DistributedSampler repeats frames to even the ranks out
                seen.setdefault(g.name, g)
            graphs = list(seen.values())
        if trainer.is_global_zero:
            path = write_submission(self.output, submission(graphs, self.method, self.num_points))
            log.info("SubmissionWriter: %d frames -> %s", len(graphs), path)
            print(f"submission: {len(graphs)} frames -> {path}")
