"""Pre-training (TopoGPT stage 1): scene-conditioned next-token prediction over lane sequences.

`PretrainModule` trains the scene encoder and ALST end to end with teacher forcing: the input is
``[scene tokens ; ids[:, :-1]]``, the target ``ids[:, 1:]``, cross-entropy over real tokens only (PAD and
positions outside `token_mask` are ignored; `topogpt.losses`). Batches follow the docs/design.md contract:
`tokens` (B, T) int64, `token_mask` (B, T) bool, `raster` (B, 2, Y, X) float32, `graph` list of LaneGraph,
optional `null_condition` (B,) bool (condition dropout: the encoder's learned null tokens replace the scene) and
`condition` (B, 2, Y, X), the degraded raster of training batches (condition degradation, a pre-training setting
of the data): the module conditions on `condition` where the batch has one, else on `raster`.

The model is a preset (`topogpt.config.name_to_config`) with field overrides, the paper's ALST or, with
`point_heads`, the `ALSTWithPointHeads` variant; its vocabulary, sequence length and raster size come from the
BEV grid and the tokenizer, which the CLI links from the DataModule.

Every `eval_every_n_epochs` validation epochs, the first `num_eval_samples` validation samples (a
fixed subset as long as the validation loader does not shuffle) are greedily decoded from their
condition (the batch's `condition` or raster, and `null_condition`; validation loaders do not degrade) and scored
against their graphs with the paper's lane-level metrics
(`LaneLevelMetrics`, OpenLane-V2 semantics, synced across DDP ranks): `val/M-P`, `val/M-R`, `val/M-T`,
`val/P@1.0`, `val/R@1.0` and `val/lane_f1` (harmonic mean of M-P and M-R). A GT-vs-generated image
(`topogpt.viz`) goes to the logger when it supports images (W&B, TensorBoard) and to
``<log_dir>/samples/epoch_XXXX.png`` in every case.

Checkpoints of earlier versions load through `topogpt.checkpoints` (a documented key mapping).
"""

from __future__ import annotations

import math
import os
from typing import Any

import numpy as np
import torch
from lightning.pytorch.cli import LRSchedulerCallable, OptimizerCallable

from topogpt.checkpoints import as_buffer, is_legacy, load_checkpoint, upgrade_checkpoint
from topogpt.config import ModelOverrides, overrides_dict
from topogpt.data.batches.pipeline import condition_of
from topogpt.data.scene.bev import PAPER_BEV, BEVGrid
from topogpt.data.scene.lane_graph import LaneGraph
from topogpt.data.scene.tokenizer import TokenizerConfig
from topogpt.generate import LaneConstraints, generate
from topogpt.lightning.base import LaneModule
from topogpt.lightning.schedule import WarmupCosineLR
from topogpt.losses import EndpointLoss, joint_tokens, token_loss
from topogpt.metrics import LaneLevelMetrics
from topogpt.models import SceneEncoder, build_alst
from topogpt.models.point_heads import EndpointHead, PointHeadsConfig


class PretrainModule(LaneModule):
    """Scene encoder + ALST trained by teacher-forced next-token prediction.

    Args:
        preset: model preset name (`topogpt.config.name_to_config`: topogpt-debug / tiny / s / m / l).
        config: `ModelConfig` fields that override the preset (`ModelOverrides`; a dict or a whole `ModelConfig`
            also work). Vocabulary, sequence length and raster size are not among them: they follow `bev` and
            `tokenizer`.
        point_heads: None for the paper's ALST; settings of the `ALSTWithPointHeads` variant otherwise.
        bev: the BEV box, raster size and point bins (linked from the DataModule).
        tokenizer: `LaneTokenizer` keyword arguments besides `bev` (linked from the DataModule).
        optimizer: LightningCLI optimizer callable (AdamW); weight decay applies to matrices only.
        scheduler: LightningCLI scheduler callable (`WarmupCosineLR`), stepped every optimizer step.
        point_label_sigma: metres; > 0 trains point tokens against a Gaussian over the neighbouring cells
            (`topogpt.losses.point_targets`); 0 = the paper's one-hot cross-entropy. `val/loss` stays the one-hot
            cross-entropy either way, comparable across settings.
        endpoint_loss_weight: > 0 adds the auxiliary start / end heat-map loss on the pointer cells
            (`topogpt.losses.EndpointLoss`, needs `point_heads`), logged as `train/endpoint_loss`; `train/loss`
            and `val/loss` stay the token cross-entropy. 0 = the paper's loss.
        joint_loss_weight: weight of the joint tokens in the training cross-entropy (`topogpt.losses.joint_tokens`:
            a lane's start where another lane ends, its end where another starts), against 1 for every other
            position; the loss is the weighted mean. 1 = the paper's loss; `val/loss` stays unweighted.
        eval_every_n_epochs: greedy-decode the fixed validation subset every N validation epochs (0 = never).
        num_eval_samples: size of that subset.
        eval_batch_size: decoding batch size.
        num_log_images: rows of the logged GT-vs-generated image.
        predict_temperature: 0 = greedy in `predict_step`; else sampling with `predict_top_k`.
        predict_top_k: top-k for sampling in `predict_step`.
        decode_order_tol: metres, or None (off): every decode (validation, predict, `generate_graphs`) keeps
            each lane's endpoints right of the previous lane's xmin minus this (the tokenizer's spatial sort;
            with `sort_key="start"`, each lane's start right of the previous lane's start;
            `topogpt.generate.LaneConstraints`). Real tokenized scenes never violate it at 1.0 m.
        decode_distinct_radius: bins, or None (off): no generated lane repeats an earlier one's start and end
            within this many bins. Real scenes do hold exact repeats where a fork is cut by the BEV edge
            (2.6 % of the Town10HD lanes), so 0 costs those few and removes the prior's duplicate lanes.
        decode_snap_radius: bins, or None (off): a generated lane's start or end within this many bins of an
            endpoint already emitted in its scene is snapped onto it, so that the endpoint rule links them
            (our option, `LaneConstraints` "snap"; measured in docs/results.md).
    """

    def __init__(
        self,
        preset: str = "topogpt-tiny",
        config: ModelOverrides | None = None,
        point_heads: PointHeadsConfig | None = None,
        bev: BEVGrid = PAPER_BEV,
        tokenizer: TokenizerConfig = TokenizerConfig(),  # noqa: B008 - frozen dataclass
        optimizer: OptimizerCallable = torch.optim.AdamW,
        scheduler: LRSchedulerCallable = WarmupCosineLR,
        point_label_sigma: float = 0.0,
        endpoint_loss_weight: float = 0.0,
        joint_loss_weight: float = 1.0,
        eval_every_n_epochs: int = 1,
        num_eval_samples: int = 16,
        eval_batch_size: int = 16,
        num_log_images: int = 4,
        predict_temperature: float = 0.0,
        predict_top_k: int | None = None,
        decode_order_tol: float | None = None,
        decode_distinct_radius: int | None = None,
        decode_snap_radius: int | None = None,
    ) -> None:
        super().__init__()
        self.save_hyperparameters(ignore=["optimizer", "scheduler"])
        self.setup_scene(bev, tokenizer)
        self.model_config = self.resolve_config(preset, overrides_dict(config))
        if point_heads is not None and not isinstance(point_heads, PointHeadsConfig):
            point_heads = PointHeadsConfig(**point_heads)
        if point_label_sigma < 0:
            raise ValueError(f"PretrainModule: point_label_sigma must be >= 0 metres, got {point_label_sigma}")
        if endpoint_loss_weight < 0 or not math.isfinite(endpoint_loss_weight):
            raise ValueError(f"PretrainModule: endpoint_loss_weight must be >= 0, got {endpoint_loss_weight}")
        if not (joint_loss_weight > 0 and math.isfinite(joint_loss_weight)):
            raise ValueError(f"PretrainModule: joint_loss_weight must be a finite number > 0, got {joint_loss_weight}")
        if endpoint_loss_weight > 0 and point_heads is None:
            raise ValueError("PretrainModule: endpoint_loss_weight > 0 needs point_heads (the pointer cells)")
        self.record_architecture(self.model_config, point_heads)
        self.encoder = SceneEncoder(self.model_config)
        self.alst = build_alst(self.model_config, point_heads, self.bev)
        # the auxiliary loss's layer is the model's (`EndpointHead`); the loss only reads it
        self.endpoint_head = EndpointHead(point_heads.pointer_dim) if endpoint_loss_weight > 0 else None
        self.endpoint_loss = (
            None if self.endpoint_head is None else EndpointLoss(self.endpoint_head, self.tokenizer, point_label_sigma)
        )
        self.decode_constraints = LaneConstraints(
            self.tokenizer, decode_order_tol, decode_distinct_radius, decode_snap_radius
        )
        self.optimizer_fn, self.scheduler_fn = optimizer, scheduler
        self.val_lanes = LaneLevelMetrics(scored=False)
        self._eval: list[tuple[torch.Tensor, LaneGraph, torch.Tensor]] = []
        self.last_eval: dict[str, Any] = {}

    # ------------------------------------------------------------------ checkpoints of earlier versions
    @classmethod
    def load_from_checkpoint(cls, checkpoint_path, *args: Any, **kwargs: Any):  # noqa: D102
        # A local checkpoint from before the BEV grid is upgraded in memory first (`topogpt.checkpoints`).
        if isinstance(checkpoint_path, (str, os.PathLike)) and os.path.isfile(checkpoint_path):
            peek = load_checkpoint(checkpoint_path)  # weights_only + mmap: no weights read, no code run; errors name it
            if isinstance(peek, dict) and is_legacy(peek):
                checkpoint_path = as_buffer(upgrade_checkpoint(peek, where=str(checkpoint_path)))
        return super().load_from_checkpoint(checkpoint_path, *args, **kwargs)

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Resuming (`--ckpt_path`) a checkpoint of an earlier version: its names mapped, its optimizer states kept
        (the parameters are in the same order, which is checked)."""
        if is_legacy(checkpoint):
            upgrade_checkpoint(checkpoint, where="--ckpt_path checkpoint")
            if checkpoint.get("optimizer_states") and list(checkpoint["state_dict"]) != [
                n for n, _ in self.named_parameters()
            ]:
                raise ValueError("--ckpt_path checkpoint: its parameters are not this model's, in this order")

    # ------------------------------------------------------------------ core
    def forward(
        self,
        raster: torch.Tensor,
        tokens: torch.Tensor,
        null_condition: torch.Tensor | None = None,
        select: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """(B, 2, Y, X) raster, (B, T) input ids -> (B, T, V) next-token logits ((S, V) at `select`)."""
        prefix, grid = self.encoder(raster, null_condition)  # (B, 2, Y, X) -> (B, N, D)
        return self.alst(prefix, tokens, grid, select=select)  # (B, T, V)

    def _check_batch(self, batch: dict[str, Any]) -> None:
        for key in ("tokens", "raster"):
            if key not in batch:
                raise ValueError(f"PretrainModule: batch lacks field {key!r} (has {sorted(batch)})")
        t = batch["tokens"]
        if t.ndim != 2 or t.dtype != torch.long or t.shape[1] < 2:
            raise ValueError(
                f"PretrainModule: batch field 'tokens' must be (B, T>=2) int64, got {tuple(t.shape)} {t.dtype}"
            )
        if "token_mask" in batch and batch["token_mask"].shape != t.shape:
            raise ValueError(
                f"PretrainModule: batch field 'token_mask' {tuple(batch['token_mask'].shape)} "
                f"!= tokens {tuple(t.shape)}"
            )

    def losses(self, batch: dict[str, Any], train: bool = False) -> dict[str, torch.Tensor]:
        """Teacher-forced losses of a batch: "loss" (token cross-entropy), "logits" (S, V) of the S scored positions,
        "valid" (B, T-1) their mask, and in training with the endpoint loss on, "endpoint".

        The LM head runs on the scored positions only (not on PAD / masked ones): the same loss, less work.
        `train` uses the Gaussian point targets of `point_label_sigma`; else one-hot targets.
        """
        self._check_batch(batch)
        tokens = batch["tokens"]
        target, valid = self.scored_positions(batch)
        null = batch.get("null_condition")
        prefix, grid = self.encoder(condition_of(batch), null)  # (B, 2, Y, X) -> (B, N, D)
        context = self.alst.condition(prefix, grid)  # computed once for the logits and the endpoint loss
        logits = self.alst(prefix, tokens[:, :-1], grid, select=valid, context=context)  # (S, V)
        sigma = self.hparams.point_label_sigma if train else 0.0
        w = self.hparams.joint_loss_weight if train else 1.0
        weight = 1.0 + (w - 1.0) * joint_tokens(tokens, self.tokenizer)[:, 1:][valid].float() if w != 1.0 else None
        out = {"loss": token_loss(logits, target[valid], self.bev, sigma, weight), "logits": logits, "valid": valid}
        if train and self.endpoint_loss is not None:
            out["endpoint"] = self.endpoint_loss(context, tokens, null)
        return out

    def training_step(self, batch: dict[str, Any], batch_idx: int) -> torch.Tensor:
        out = self.losses(batch, train=True)
        loss, b = out["loss"], batch["tokens"].shape[0]
        self.log("train/loss", loss, prog_bar=True, batch_size=b)
        if "endpoint" in out:
            self.log("train/endpoint_loss", out["endpoint"], batch_size=b)
            loss = loss + self.hparams.endpoint_loss_weight * out["endpoint"]
        return loss

    def validation_step(self, batch: dict[str, Any], batch_idx: int, dataloader_idx: int = 0) -> torch.Tensor:
        out = self.losses(batch)
        loss, logits, valid = out["loss"], out["logits"], out["valid"]
        b = batch["tokens"].shape[0]
        acc = self.token_accuracy(logits, batch["tokens"][:, 1:], valid)
        self.log("val/loss", loss, prog_bar=True, batch_size=b, sync_dist=True)
        self.log("val/token_acc", acc, prog_bar=True, batch_size=b, sync_dist=True)
        if self.eval_epoch() and dataloader_idx == 0 and "graph" in batch:
            null = batch.get("null_condition")
            null = torch.zeros(b, dtype=torch.bool) if null is None else null.detach().bool().cpu()
            for r, g, nc in zip(condition_of(batch), batch["graph"], null, strict=True):
                if len(self._eval) >= self.hparams.num_eval_samples:
                    break
                self._eval.append((r.detach(), g, nc))
        return loss

    def decode_collected(self, samples: list) -> tuple[list[LaneGraph], list[LaneGraph], list[np.ndarray]]:
        """(raster, graph, null condition) samples -> greedy decodes of their conditions, GTs, rasters."""
        rasters = torch.stack([r for r, _, _ in samples])
        null = torch.stack([n for _, _, n in samples]).to(self.device)
        preds = self.generate_graphs(rasters, null)
        return preds, [g for _, g, _ in samples], [r.float().cpu().numpy() for r in rasters]

    # ------------------------------------------------------------------ generation
    @torch.no_grad()
    def generate_graphs(
        self,
        raster: torch.Tensor,
        null_condition: torch.Tensor | None = None,
        temperature: float = 0.0,
        top_k: int | None = None,
        generator: torch.Generator | None = None,
    ) -> list[LaneGraph]:
        """(B, 2, Y, X) rasters -> B generated LaneGraphs (scores = lane confidence), in chunks."""

        def decode(s: int, e: int) -> list[LaneGraph]:
            nc = None if null_condition is None else null_condition[s:e]
            prefix, grid = self.encoder(raster[s:e].to(self.device), nc)
            return generate(
                self.alst, prefix, grid, self.tokenizer, temperature=temperature, top_k=top_k, generator=generator,
                constraints=self.decode_constraints,
            ).graphs  # fmt: skip

        return self.in_chunks(raster.shape[0], decode)

    def predict_step(self, batch: dict[str, Any], batch_idx: int, dataloader_idx: int = 0) -> list[LaneGraph]:
        """Generated LaneGraphs for the batch's rasters (honours `null_condition`)."""
        if "raster" not in batch:
            raise ValueError(f"PretrainModule.predict_step: batch lacks field 'raster' (has {sorted(batch)})")
        return self.generate_graphs(
            condition_of(batch),
            batch.get("null_condition"),
            self.hparams.predict_temperature,
            self.hparams.predict_top_k,
        )
