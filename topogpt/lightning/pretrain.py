"""Pre-training (TopoGPT stage 1): scene-conditioned next-token prediction over lane sequences.

`PretrainModule` trains the scene encoder and ALST end to end with teacher forcing: the input is
``[scene tokens ; ids[:, :-1]]``, the target ``ids[:, 1:]``, cross-entropy over real tokens only (PAD and
positions outside `token_mask` are ignored). Batches follow the DESIGN.md contract: `tokens` (B, T)
int64, `token_mask` (B, T) bool, `raster` (B, 2, Y, X) float32, `graph` list of LaneGraph, optional
`null_condition` (B,) bool (condition dropout: the encoder's learned null tokens replace the scene).

Every `eval_every_n_epochs` validation epochs, the first `num_eval_samples` validation samples (a
fixed subset as long as the validation loader does not shuffle) are greedily decoded from their
condition (the batch's raster and `null_condition`: give the validation loader undegraded conditions
for full-raster scores) and scored against their graphs with the paper's lane-level metrics
(`topogpt.metrics`, OpenLane-V2 semantics): `val/M-P`, `val/M-R`, `val/M-T`, `val/P@1.0`, `val/R@1.0`
and `val/lane_f1` (harmonic mean of M-P and M-R). A GT-vs-generated image
(drawn with OpenCV) goes to the logger when it supports images (W&B, TensorBoard) and to
``<log_dir>/samples/epoch_XXXX.png`` in every case.
"""

from __future__ import annotations

import math
import os
import warnings
from typing import Any

import cv2
import lightning as L
import numpy as np
import torch
import torch.nn.functional as F
from lightning.pytorch.cli import LRSchedulerCallable, OptimizerCallable
from torch.optim.lr_scheduler import LRScheduler

from topogpt.config import ModelConfig
from topogpt.data.lane_graph import LaneGraph
from topogpt.data.tokenizer import LaneTokenizer
from topogpt.generate import LaneConstraints, generate, lane_groups
from topogpt.metrics.functional import lane_level_metrics
from topogpt.models import ALST, SceneEncoder
from topogpt.models.alst import point_cells
from topogpt.types import NUM_SPECIAL


# ---------------------------------------------------------------------------- schedule
class WarmupCosineLR(LRScheduler):
    """Linear warm-up to the base LR, then cosine decay to `min_lr_ratio` * base at `max_steps` (per step).

    Args:
        optimizer: wrapped optimizer.
        warmup_steps: steps of linear warm-up.
        max_steps: end of the cosine; None = `trainer.estimated_stepping_batches` (set by `PretrainModule`
            in `configure_optimizers`, also on resume), constant after warm-up until then.
        min_lr_ratio: final LR as a fraction of the base LR.
    """

    def __init__(
        self,
        optimizer: torch.optim.Optimizer,
        warmup_steps: int = 200,
        max_steps: int | None = None,
        min_lr_ratio: float = 0.1,
        last_epoch: int = -1,
    ) -> None:
        if warmup_steps < 0 or not 0.0 <= min_lr_ratio <= 1.0:
            raise ValueError(
                f"WarmupCosineLR: warmup_steps >= 0 and 0 <= min_lr_ratio <= 1, got {warmup_steps}, {min_lr_ratio}"
            )
        self.warmup_steps, self.max_steps, self.min_lr_ratio = int(warmup_steps), max_steps, float(min_lr_ratio)
        self.max_steps_from_trainer = False
        super().__init__(optimizer, last_epoch)

    def set_max_steps_from_trainer(self, max_steps: int) -> None:
        """Late-bound end of the cosine; it survives `load_state_dict`, so a resumed run that trains longer
        stretches the schedule to its own length (an identical run gets the identical schedule)."""
        self.max_steps, self.max_steps_from_trainer = int(max_steps), True

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        keep = (self.max_steps, True) if self.max_steps_from_trainer else None
        super().load_state_dict(state_dict)
        if keep is not None:
            self.max_steps, self.max_steps_from_trainer = keep

    def factor(self, step: int) -> float:
        """LR multiplier at optimizer step `step`."""
        if step < self.warmup_steps:
            return (step + 1) / self.warmup_steps
        if self.max_steps is None:
            return 1.0
        progress = min(1.0, (step - self.warmup_steps) / max(1, self.max_steps - self.warmup_steps))
        return self.min_lr_ratio + (1.0 - self.min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))

    def get_lr(self) -> list[float]:
        return [base * self.factor(self.last_epoch) for base in self.base_lrs]


# ---------------------------------------------------------------------------- scoring / drawing
def draw_lane_graph(
    graph: LaneGraph,
    x_range=(-52.0, 52.0),
    y_range=(-32.0, 32.0),
    size=(160, 256),
    color=(255, 255, 255),
    canvas: np.ndarray | None = None,
) -> np.ndarray:
    """Draw lanes as polylines with a dot at each start, on an (H, W, 3) uint8 RGB image (y up)."""
    h, w = size
    img = np.zeros((h, w, 3), np.uint8) if canvas is None else canvas
    if graph.num_lanes:
        xy = graph.lanes.astype(np.float64)
        col = (xy[..., 0] - x_range[0]) / (x_range[1] - x_range[0]) * w
        row = (1.0 - (xy[..., 1] - y_range[0]) / (y_range[1] - y_range[0])) * h  # y up in the picture
        pts = np.round(np.stack([col, row], axis=-1)).astype(np.int32)  # (M, K, 2)
        cv2.polylines(img, list(pts), False, color, 1, cv2.LINE_AA)
        for p in pts[:, 0]:
            cv2.circle(img, (int(p[0]), int(p[1])), 2, color, -1)
    return img


def render_comparison(raster: np.ndarray, gt: LaneGraph, pred: LaneGraph, **kw: Any) -> np.ndarray:
    """One row [raster occupancy | GT (green) | generated (red) | overlay] as (H, 4 W + 3, 3) uint8."""
    occ = (np.abs(raster).sum(axis=0) > 0)[::-1]  # (Y, X), flipped so y points up like the drawings
    h, w = occ.shape
    ras = np.repeat((occ * 200).astype(np.uint8)[..., None], 3, axis=2)
    g = draw_lane_graph(gt, size=(h, w), color=(0, 220, 0), **kw)
    p = draw_lane_graph(pred, size=(h, w), color=(255, 60, 60), **kw)
    both = draw_lane_graph(pred, size=(h, w), color=(255, 60, 60), canvas=g.copy(), **kw)
    sep = np.full((h, 1, 3), 128, np.uint8)
    return np.concatenate([ras, sep, g, sep, p, sep, both], axis=1)


# ---------------------------------------------------------------------------- module
class PretrainModule(L.LightningModule):
    """Scene encoder + ALST trained by teacher-forced next-token prediction.

    Args:
        config: model architecture (`ModelConfig()` is the tiny preset). Typed as the plain dataclass so
            LightningCLI exposes `--model.config.<field>` and can link `model.config.vocab_size`; a dict
            (checkpoint reload) or a preset name (notebooks) also works at run time.
        tokenizer: `LaneTokenizer` keyword arguments (must agree with the data's tokenizer).
        optimizer: LightningCLI optimizer callable (AdamW); weight decay applies to matrices only.
        scheduler: LightningCLI scheduler callable (`WarmupCosineLR`), stepped every optimizer step.
        label_smoothing: cross-entropy label smoothing.
        point_label_sigma: metres; > 0 trains point tokens against a Gaussian over the neighbouring cells
            (weights exp(-d^2 / 2 sigma^2) by the distance d between cell centres, up to ceil(2 sigma / bin)
            cells away) instead of
            the one-hot cell, so a prediction one bin off is a near miss rather than as wrong as any other
            cell; the lane metrics score metres, not cells. 0 = the paper's one-hot cross-entropy.
            `val/loss` stays the one-hot cross-entropy either way, comparable across settings.
        endpoint_loss_weight: > 0 adds an auxiliary loss on the scene point head's cell features (needs
            `config.point_scene_head`): a linear head scores every point cell as a lane start and as a lane end,
            trained by cross-entropy over the cells against the scene's start / end cells (each target spread
            like `point_label_sigma`). Every lane in the scene supervises the cells at once, where the decoder
            learns one lane per token; starts and ends inside the box (forks, merges) are where the tiny prior
            fails. Null-condition rows are skipped. Logged as `train/endpoint_loss`; `train/loss` and
            `val/loss` stay the token cross-entropy. 0 = the paper's loss.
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
    """

    def __init__(
        self,
        config: ModelConfig,
        tokenizer: dict[str, Any] | None = None,
        optimizer: OptimizerCallable = torch.optim.AdamW,
        scheduler: LRSchedulerCallable = WarmupCosineLR,
        label_smoothing: float = 0.0,
        point_label_sigma: float = 0.0,
        eval_every_n_epochs: int = 1,
        num_eval_samples: int = 16,
        eval_batch_size: int = 16,
        num_log_images: int = 4,
        predict_temperature: float = 0.0,
        predict_top_k: int | None = None,
        decode_order_tol: float | None = None,
        decode_distinct_radius: int | None = None,
        endpoint_loss_weight: float = 0.0,
    ) -> None:
        super().__init__()
        self.save_hyperparameters(ignore=["optimizer", "scheduler"])
        if config is None:
            config = ModelConfig()
        elif isinstance(config, str):
            config = ModelConfig.from_name(config)
        elif isinstance(config, dict):
            config = ModelConfig(**config)
        self.tokenizer = LaneTokenizer(**(tokenizer or {}))
        if self.tokenizer.vocab_size != config.vocab_size:
            raise ValueError(
                f"PretrainModule: model config vocab_size={config.vocab_size} but the tokenizer has "
                f"vocab_size={self.tokenizer.vocab_size} (n_bins {self.tokenizer.n_bins_x} x {self.tokenizer.n_bins_y})"
            )
        if self.tokenizer.max_length > config.block_size:
            raise ValueError(
                f"PretrainModule: model config block_size={config.block_size} is shorter than the tokenizer's "
                f"max_length={self.tokenizer.max_length} (max_lanes={self.tokenizer.max_lanes})"
            )
        if point_label_sigma < 0:
            raise ValueError(f"PretrainModule: point_label_sigma must be >= 0 metres, got {point_label_sigma}")
        self.hparams["config"] = config.to_dict()  # plain data in hparams.yaml and checkpoints
        self.model_config = config
        self.encoder = SceneEncoder(config)
        self.alst = ALST(config)
        if endpoint_loss_weight < 0 or not math.isfinite(endpoint_loss_weight):
            raise ValueError(f"PretrainModule: endpoint_loss_weight must be >= 0, got {endpoint_loss_weight}")
        if endpoint_loss_weight > 0 and not config.point_scene_head:
            raise ValueError("PretrainModule: endpoint_loss_weight > 0 needs config.point_scene_head (its cells)")
        # (start, end) logits per point cell; only with the auxiliary loss, so paper checkpoints keep their keys
        self.endpoint_head = torch.nn.Linear(config.point_scene_dim, 2) if endpoint_loss_weight > 0 else None
        self.decode_constraints = LaneConstraints(self.tokenizer, decode_order_tol, decode_distinct_radius)
        self.optimizer_fn, self.scheduler_fn = optimizer, scheduler
        self._eval: list[tuple[torch.Tensor, LaneGraph, torch.Tensor]] = []
        self.last_eval: dict[str, Any] = {}

    # ------------------------------------------------------------------ core
    def forward(
        self,
        raster: torch.Tensor,
        tokens: torch.Tensor,
        null_condition: torch.Tensor | None = None,
        select: torch.Tensor | None = None,
        return_cells: bool = False,
    ):
        """(B, 2, Y, X) raster, (B, T) input ids -> (B, T, V) next-token logits ((S, V) at `select`);
        with `return_cells` also the scene point head's (B, C, dp) cell features (`ALST.forward`)."""
        prefix, grid = self.encoder(raster, null_condition)  # (B, 2, Y, X) -> (B, N, D)
        return self.alst(prefix, tokens, grid, select=select, return_cells=return_cells)  # (B, T, V)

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

    def _loss(
        self, batch: dict[str, Any], soft: bool = False, extra: dict[str, torch.Tensor] | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Teacher-forced cross-entropy; also the (S, V) logits of the S scored positions and their (B, T-1) mask.

        The LM head runs on the scored positions only (not on PAD / masked ones): the same loss, less work.
        `soft` uses the Gaussian point targets of `point_label_sigma` (training); else one-hot targets.
        With the endpoint head on, a dict `extra` receives the auxiliary loss under "endpoint".
        """
        self._check_batch(batch)
        tokens = batch["tokens"]
        target = tokens[:, 1:]
        valid = target != self.tokenizer.pad_id
        if "token_mask" in batch:
            valid &= batch["token_mask"][:, 1:].bool()
        cells_wanted = extra is not None and self.endpoint_head is not None
        null = batch.get("null_condition")
        out = self(batch["raster"], tokens[:, :-1], null, select=valid, return_cells=cells_wanted)
        logits, cells = out if cells_wanted else (out, None)  # (S, V), (B, C, dp) or None
        if cells is not None:
            extra["endpoint"] = self.endpoint_loss(cells, tokens, null)
        if logits.shape[0] == 0:  # nothing to score (all PAD / masked): a zero loss, not NaN
            return logits.float().sum() * 0.0, logits, valid
        ls, sigma = self.hparams.label_smoothing, self.hparams.get("point_label_sigma", 0.0)
        if not (soft and sigma > 0):
            return F.cross_entropy(logits.float(), target[valid], label_smoothing=ls), logits, valid
        ids, weight = self.point_targets(target[valid], sigma)  # (S, K), (S, K)
        logp = logits.float().log_softmax(-1)  # (S, V)
        loss = -(weight * logp.gather(1, ids)).sum(1)  # (S,)
        if ls:
            loss = (1 - ls) * loss - ls * logp.mean(1)
        return loss.mean(), logits, valid

    def endpoint_loss(
        self, cells: torch.Tensor, tokens: torch.Tensor, null_condition: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Cross-entropy over the C point cells of each scene's lane start and end cells (`endpoint_loss_weight`).

        Args:
            cells: (B, C, dp) scene point head features, C = ny * nx in token order.
            tokens: (B, T) full token sequences; a lane's start follows its SEP, its end is the tokenizer's
                `end_slot`-th point token after the start (the last one, before the next SEP, in the paper's order).
            null_condition: optional (B,) bool; those rows are not scored.

        Returns:
            Mean over all start and end targets of -sum_k w_k log softmax_cells(logits)[cell_k] (0 if none).
        """
        # B batch, C cells, M lanes per row, E endpoints in the batch, K neighbour cells per endpoint
        tok = self.tokenizer
        logp = self.endpoint_head(cells).float().log_softmax(dim=1)  # (B, C, 2): over the cells, per kind
        groups = lane_groups(tokens)  # (B, M, 5): SEP, then the point tokens; the start first, the end at end_slot
        ends = groups[:, :, [1, 1 + tok.end_slot]]  # (B, M, [start, end])
        lanes = (groups[:, :, 0] == tok.sep_id) & (ends >= NUM_SPECIAL).all(-1)  # (B, M)
        if null_condition is not None:
            lanes = lanes & ~null_condition.to(torch.bool)[:, None]
        row, lane = lanes.nonzero(as_tuple=True)  # (E/2,) each
        rows = torch.cat([row, row])  # (E,)
        ids = ends[row, lane].T.reshape(-1)  # (E,) point token ids: all starts, then all ends
        kind = torch.repeat_interleave(torch.arange(2, device=rows.device), len(row))  # 0 start, 1 end
        if rows.numel() == 0:
            return logp.sum() * 0.0
        sigma = self.hparams.get("point_label_sigma", 0.0)
        if sigma > 0:
            nbr, weight = self.point_targets(ids, sigma)  # (E, K), (E, K)
        else:
            nbr, weight = ids[:, None], torch.ones_like(ids, dtype=logp.dtype)[:, None]
        picked = logp[rows[:, None], nbr - NUM_SPECIAL, kind[:, None]]  # (E, K)
        return -(weight * picked).sum(1).mean()

    def point_targets(self, target: torch.Tensor, sigma: float) -> tuple[torch.Tensor, torch.Tensor]:
        """(S,) target ids -> (S, K) neighbour ids and (S, K) weights summing to 1 (`point_label_sigma`).

        Point tokens spread over the cells up to ceil(2 sigma / bin) away (clipped to the grid); special tokens
        keep one-hot.
        """
        tok = self.tokenizer
        nx, ny = tok.n_bins_x, tok.n_bins_y
        bx, by = (float(b) for b in tok.bin_size)
        rx, ry = (math.ceil(2 * sigma / b) for b in (bx, by))  # neighbour radius in cells
        dev = target.device
        offsets_y, offsets_x = torch.arange(-ry, ry + 1, device=dev), torch.arange(-rx, rx + 1, device=dev)
        dy, dx = torch.meshgrid(offsets_y, offsets_x, indexing="ij")
        dx, dy = dx.flatten(), dy.flatten()  # (K,)
        w0 = torch.exp(-0.5 * ((dx * bx) ** 2 + (dy * by) ** 2) / sigma**2)  # (K,)
        cell, point = point_cells(target, (nx, ny))
        qx, qy = (cell % nx)[:, None] + dx, (cell // nx)[:, None] + dy  # (S, K)
        inside = (qx >= 0) & (qx < nx) & (qy >= 0) & (qy < ny) & point[:, None]
        centre = (dx == 0) & (dy == 0)  # (K,)
        ids = torch.where(inside, NUM_SPECIAL + qy * nx + qx, target[:, None])  # (S, K)
        weight = torch.where(inside, w0, torch.zeros((), device=target.device))
        weight = torch.where(point[:, None], weight, centre.to(weight.dtype))  # specials: one-hot
        return ids, weight / weight.sum(1, keepdim=True)

    def training_step(self, batch: dict[str, Any], batch_idx: int) -> torch.Tensor:
        extra: dict[str, torch.Tensor] = {}
        loss, _, _ = self._loss(batch, soft=True, extra=extra)
        b = batch["tokens"].shape[0]
        self.log("train/loss", loss, prog_bar=True, batch_size=b)
        if "endpoint" in extra:
            self.log("train/endpoint_loss", extra["endpoint"], batch_size=b)
            loss = loss + self.hparams.endpoint_loss_weight * extra["endpoint"]
        return loss

    def validation_step(self, batch: dict[str, Any], batch_idx: int, dataloader_idx: int = 0) -> torch.Tensor:
        loss, logits, valid = self._loss(batch)
        b = batch["tokens"].shape[0]
        acc = (logits.argmax(-1) == batch["tokens"][:, 1:][valid]).sum().float() / valid.sum().clamp(min=1)
        self.log("val/loss", loss, prog_bar=True, batch_size=b, sync_dist=True)
        self.log("val/token_acc", acc, prog_bar=True, batch_size=b, sync_dist=True)
        if self._eval_epoch() and dataloader_idx == 0 and "graph" in batch:
            null = batch.get("null_condition")
            null = torch.zeros(b, dtype=torch.bool) if null is None else null.detach().bool().cpu()
            for r, g, nc in zip(batch["raster"], batch["graph"], null, strict=True):
                if len(self._eval) >= self.hparams.num_eval_samples:
                    break
                self._eval.append((r.detach(), g, nc))
        return loss

    def _eval_epoch(self) -> bool:
        n = self.hparams.eval_every_n_epochs
        trainer = self._trainer
        if n <= 0 or (trainer is not None and trainer.sanity_checking):
            return False
        return (self.current_epoch + 1) % n == 0

    def on_validation_epoch_start(self) -> None:
        self._eval = []

    def on_validation_epoch_end(self) -> None:
        if not self._eval:
            return
        rasters = torch.stack([r for r, _, _ in self._eval])
        gts = [g for _, g, _ in self._eval]
        null = torch.stack([n for _, _, n in self._eval]).to(rasters.device)
        self._eval = []
        preds = self.generate_graphs(rasters, null)
        scores = self.score_lanes(preds, gts)
        for key in ("M-P", "M-R", "M-T", "P@1.0", "R@1.0", "lane_f1"):
            self.log(f"val/{key}", float(scores[key]), sync_dist=False)
        self.log("val/gen_lanes_per_scene", sum(p.num_lanes for p in preds) / max(1, len(preds)))
        n = min(self.hparams.num_log_images, len(preds))
        image = None
        if n:
            bev = {"x_range": self.tokenizer.x_range, "y_range": self.tokenizer.y_range}  # the raster's box too
            image = np.concatenate(
                [render_comparison(rasters[i].float().cpu().numpy(), gts[i], preds[i], **bev) for i in range(n)]
            )
            self._log_image("val/samples", image)
        self.last_eval = {"scores": scores, "preds": preds, "gts": gts, "image": image}

    def score_lanes(self, preds: list[LaneGraph], gts: list[LaneGraph]) -> dict[str, float]:
        """Lane-level metrics of generated vs GT graphs, score-free (greedy decoding has no cut-off to pick)."""
        m = lane_level_metrics([p.replace(scores=None) for p in preds], gts, scored=False)
        out = {k: float(v) for k, v in m.items() if np.ndim(v) == 0}
        p, r = out["M-P"], out["M-R"]
        out["lane_f1"] = 2 * p * r / (p + r) if p + r > 0 else 0.0
        return out

    def _log_image(self, key: str, image: np.ndarray) -> None:
        """To W&B / TensorBoard when attached, and always as a PNG under the trainer's log dir."""
        step = self.global_step
        for logger in self.loggers:
            if hasattr(logger, "log_image"):  # WandbLogger (and others with the same API)
                logger.log_image(key=key, images=[image], step=step)
            elif hasattr(getattr(logger, "experiment", None), "add_image"):  # TensorBoard
                logger.experiment.add_image(key, image, step, dataformats="HWC")
        log_dir = self._trainer.log_dir if self._trainer is not None else None
        if log_dir and self._trainer.is_global_zero:
            out = os.path.join(log_dir, "samples")
            os.makedirs(out, exist_ok=True)
            cv2.imwrite(os.path.join(out, f"epoch_{self.current_epoch:04d}.png"), image[..., ::-1])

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
        out: list[LaneGraph] = []
        bs = max(1, self.hparams.eval_batch_size)
        was_training = self.training
        self.eval()
        try:
            for s in range(0, raster.shape[0], bs):
                nc = None if null_condition is None else null_condition[s : s + bs]
                prefix, grid = self.encoder(raster[s : s + bs].to(self.device), nc)
                res = generate(
                    self.alst,
                    prefix,
                    grid,
                    self.tokenizer,
                    temperature=temperature,
                    top_k=top_k,
                    generator=generator,
                    constraints=self.decode_constraints,
                )
                out.extend(res.graphs)
        finally:
            self.train(was_training)
        return out

    def predict_step(self, batch: dict[str, Any], batch_idx: int, dataloader_idx: int = 0) -> list[LaneGraph]:
        """Generated LaneGraphs for the batch's rasters (honours `null_condition`)."""
        if "raster" not in batch:
            raise ValueError(f"PretrainModule.predict_step: batch lacks field 'raster' (has {sorted(batch)})")
        return self.generate_graphs(
            batch["raster"], batch.get("null_condition"), self.hparams.predict_temperature, self.hparams.predict_top_k
        )

    # ------------------------------------------------------------------ optimisation
    def configure_optimizers(self):
        decay, no_decay = [], []
        for name, p in self.named_parameters():
            if not p.requires_grad:
                continue
            (decay if p.ndim >= 2 and "wte" not in name and "null_tokens" not in name else no_decay).append(p)
        groups = [{"params": decay}, {"params": no_decay, "weight_decay": 0.0}]
        optimizer = self.optimizer_fn(groups)
        scheduler = self.scheduler_fn(optimizer)
        if isinstance(scheduler, WarmupCosineLR) and scheduler.max_steps is None and self._trainer is not None:
            try:
                scheduler.set_max_steps_from_trainer(int(self.trainer.estimated_stepping_batches))
            except Exception as err:  # e.g. an infinite iterable dataset without max_steps
                msg = f"WarmupCosineLR: no max_steps and none estimable ({err}); constant LR after warm-up"
                warnings.warn(msg, stacklevel=2)
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}
