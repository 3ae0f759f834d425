"""Fine-tuning (TopoGPT stage 2): multi-view cameras -> BEV tokens -> flow adapter -> the pre-trained ALST.

`FinetuneModule` is built from a `PretrainModule` checkpoint (`pretrained`): it copies the scene encoder (frozen:
it turns the GT raster into the flow target, the scene tokens ALST was pre-trained on) and ALST, after checking
that the run's BEV grid, tokenizer and any model fields it sets agree with the checkpoint's (a mismatch fails with
the field named). Per batch (the docs/design.md contract with cameras: `images`, `intrinsics`, `cam_to_ego`,
`image_hw`, plus `raster` and `tokens`):

    x0    = BEVEncoder(images, K, cam_to_ego)        # ResNet + FPN fusion, Simple-BEV lift, pooled to the token grid
    x1    = SceneEncoder(raster)                      # frozen, no gradient: the target
    X_bev = x0 + Euler steps of the DiT velocity      # adapter.steps unrolled with gradients (0: X_bev = x0)
    L = flow_weight * L_flow(x0, x1) + align_weight * MSE(X_bev, x1) + lane_weight * CE(ALST(X_bev), tokens)

L_flow is the velocity MSE on z_t = (1 - t) x0 + t x1 (`FlowAdapter.flow_loss`); L_lane is back-propagated through
the unrolled steps into the adapter, the BEV encoder and the backbone. The paper's ablations are settings (the rows
of Tables 4 and 5, `configs/finetune/losses/`):
- "w/o flow" = `adapter.steps: 0` = Table 5's N_flow = 0: the DiT runs once and its output is X_bev
  (`FlowAdapter.direct`), trained by L_align + L_lane; there is no path, so no L_flow;
- "w/ flow, L_align only" = `lane_weight: 0`: L_flow + L_align. Nothing then back-propagates into ALST, so its
  trainable part (LoRA, or all of it) is frozen: under DDP no parameter is left without a gradient;
- "w/ flow, L_lane only" = `align_weight: 0`: L_flow + L_lane;
- N_flow = `adapter.steps`.
The flow target is the batch's `raster`, the GT raster of its lanes: condition degradation (a pre-training setting of
the data) writes a separate `condition` field that this module never reads (`topogpt.data.batches.pipeline`), so no data
setting can hand it a degraded target.

Schemes (the paper's Table 3) say what of ALST trains; the BEV encoder, the adapter and the height head always do:
- `scratch`: ALST randomly initialised and trained in full; there is no pre-trained scene encoder, so no flow
  target: L_flow and L_align are not computed whatever their weights, L_lane alone trains (the paper's "From
  Scratch"); a checkpoint, when given, only supplies the architecture;
- `freeze`: the pre-trained ALST frozen; `lora`: frozen, with LoRA adapters (`topogpt.models.lora`) that train;
- `full`: the pre-trained ALST trained in full.

A fine-tuned checkpoint stands alone: it holds the resolved architecture (preset, config, point heads), the BEV
grid, the tokenizer and every weight, the frozen scene encoder included, and saves `pretrained` (and the backbone's
initial `weights`) as None, so `load_from_checkpoint`, `cli.py validate / predict --ckpt_path` and resuming never
read the pre-training file (the CLI takes the architecture from the checkpoint; `topogpt.cli`). `pretrained` matters
only when a fine-tuning run starts; the file it named is kept as `pretrained_from` in the checkpoint.
`save_pretrained(dir)` / `FinetuneModule.from_pretrained(dir)` write and read the Hugging Face layout
(`topogpt.lightning.base.LaneModule`). The parts' settings are the models' own configs (`BEVEncoderConfig`,
`FlowAdapterConfig` without its width, `LoraConfig`, `HeightConfig`); the layers live in `topogpt.models`, the
losses in `topogpt.losses`.

Inference (validation decodes, `predict_step`): the deterministic Euler steps, greedy decoding under the lane grammar
(`topogpt.generate`), topology from endpoints within the tokenizer's 0.5 m, lanes lifted to 3-D by `height`:
a constant z (`mode: constant`, `value`: the road height in the ego frame, -0.33 m on subset A, 0 on B), or a
1x1-conv height map on the BEV features (`mode: head`) trained by L1 against the GT lanes' z at their BEV cells
(frames without z are left out of that loss). Validation logs `val/loss` (the lane cross-entropy, comparable across
schemes), `val/align`, `val/cosine` (per-token cosine of X_bev and x1) and, every `eval_every_n_epochs`, the
lane-level and point-level metrics of the decoded fixed subset. `predict_step` returns LaneGraphs (scores = lane
confidence, z filled); `topogpt.lightning.submission.SubmissionWriter` writes them as an OpenLane-V2 submission.
"""

from __future__ import annotations

import logging
from dataclasses import asdict
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
from lightning.pytorch.cli import LRSchedulerCallable, OptimizerCallable

from topogpt.checkpoints import CheckpointError, field_mismatches, read_checkpoint
from topogpt.config import ModelConfig, ModelOverrides, overrides_dict
from topogpt.data.scene.bev import PAPER_BEV, BEVGrid
from topogpt.data.scene.lane_graph import LaneGraph
from topogpt.data.scene.tokenizer import TokenizerConfig
from topogpt.generate import LaneConstraints, generate
from topogpt.lightning.base import LaneModule
from topogpt.lightning.schedule import WarmupCosineLR
from topogpt.losses import height_loss, token_loss
from topogpt.metrics import LaneLevelMetrics, PointLevelMetrics
from topogpt.models import SceneEncoder, build_alst
from topogpt.models.bev_encoder import BEVEncoder, BEVEncoderConfig
from topogpt.models.flow_adapter import FlowAdapter, FlowAdapterConfig, token_cosine
from topogpt.models.height import HeightConfig, HeightHead, lift_lanes
from topogpt.models.lora import LoraConfig, add_lora
from topogpt.models.point_heads import PointHeadsConfig

log = logging.getLogger(__name__)

SCHEMES = ("scratch", "freeze", "lora", "full")
CAMERA_FIELDS = ("images", "intrinsics", "cam_to_ego")


class FinetuneModule(LaneModule):
    """BEV encoder + flow adapter + the pre-trained ALST (module docstring).

    Args:
        pretrained: a PretrainModule checkpoint (required but for `scheme: scratch`, which may instead name its
            architecture with `preset` / `config` / `point_heads`).
        scheme: scratch | freeze | lora | full (module docstring).
        preset, config, point_heads: the model without a checkpoint; with one, any field given must agree with it.
        bev, tokenizer: linked from the DataModule; must agree with the checkpoint's.
        bev_encoder, adapter, lora, height: the parts' settings.
        flow_weight, align_weight, lane_weight: loss weights (the paper's Table 4 switches).
        optimizer, scheduler: LightningCLI callables over the trainable parameters.
        eval_every_n_epochs, num_eval_samples, eval_batch_size, num_log_images: validation decoding.
        point_metrics: also score the point-level metrics (`PointLevelMetrics`, OpenLane-V2 preset).
        decode_order_tol, decode_distinct_radius, decode_snap_radius: decoding constraints (as `PretrainModule`).
    """

    def __init__(
        self,
        pretrained: str | None = None,
        scheme: Literal["scratch", "freeze", "lora", "full"] = "lora",
        preset: str | None = None,
        config: ModelOverrides | None = None,
        point_heads: PointHeadsConfig | None = None,
        bev: BEVGrid = PAPER_BEV,
        tokenizer: TokenizerConfig = TokenizerConfig(),  # noqa: B008 - frozen dataclass
        bev_encoder: BEVEncoderConfig = BEVEncoderConfig(),  # noqa: B008 - frozen dataclasses
        adapter: FlowAdapterConfig = FlowAdapterConfig(),  # noqa: B008 - its width is the pre-trained model's
        lora: LoraConfig = LoraConfig(),  # noqa: B008
        height: HeightConfig = HeightConfig(),  # noqa: B008
        flow_weight: float = 1.0,
        align_weight: float = 1.0,
        lane_weight: float = 1.0,
        optimizer: OptimizerCallable = torch.optim.AdamW,
        scheduler: LRSchedulerCallable = WarmupCosineLR,
        eval_every_n_epochs: int = 1,
        num_eval_samples: int = 16,
        eval_batch_size: int = 16,
        num_log_images: int = 4,
        point_metrics: bool = True,
        decode_order_tol: float | None = None,
        decode_distinct_radius: int | None = None,
        decode_snap_radius: int | None = None,
    ) -> None:
        super().__init__()
        _check_scheme(scheme, flow_weight, align_weight, lane_weight)
        self.save_hyperparameters(ignore=["optimizer", "scheduler"])
        self.setup_scene(bev, tokenizer)
        self.settings = {
            "bev_encoder": _config(BEVEncoderConfig, bev_encoder),
            "adapter": _config(FlowAdapterConfig, adapter),
            "lora": _config(LoraConfig, lora),
            "height": _config(HeightConfig, height),
        }
        state = None
        self.pretrained_from: str | None = None  # the PretrainModule file the starting weights came from
        self._restored = False  # set when a fine-tuning checkpoint is loaded into this module (resume)
        if pretrained:
            state, cfg, heads, preset = self._from_checkpoint(str(pretrained), preset, config, point_heads)
            self.pretrained_from = str(pretrained)
        else:  # scratch, or the architecture of a fine-tuning checkpoint that is about to be loaded
            preset = preset or "topogpt-tiny"
            cfg = self.resolve_config(preset, overrides_dict(config), strict=False)
            heads = None if point_heads is None else PointHeadsConfig(**_plain_heads(point_heads))
        self.model_config, self.point_heads_config = cfg, heads
        self.settings["adapter"] = self.settings["adapter"].with_width(cfg.n_embd)
        settings = {k: asdict(v) for k, v in self.settings.items()}
        settings["adapter"].pop("width")  # the pre-trained model's, not a setting
        self.record_architecture(cfg, heads, preset=preset, **settings)
        self.encoder = SceneEncoder(cfg)
        self.alst = build_alst(cfg, heads, self.bev)
        if state is not None:
            self.encoder.load_state_dict(_prefixed(state, "encoder."))
            if scheme != "scratch":
                self.alst.load_state_dict(_prefixed(state, "alst."))
        self._choose_trainable(scheme, lane_weight)
        self.has_target = scheme != "scratch"
        if not self.has_target and (flow_weight > 0 or align_weight > 0):
            log.info("FinetuneModule: scheme 'scratch' has no pre-trained flow target: L_flow and L_align are off")
        b = self.settings["bev_encoder"]
        self.bev_encoder = BEVEncoder(self.bev, cfg.scene_grid, cfg.n_embd, **asdict(b))
        self.adapter = FlowAdapter(self.settings["adapter"], cfg.scene_grid)
        h = self.settings["height"]
        self.height_head = HeightHead(self.bev, b.channels, h.value) if h.mode == "head" else None
        self.decode_constraints = LaneConstraints(
            self.tokenizer, decode_order_tol, decode_distinct_radius, decode_snap_radius
        )
        self.optimizer_fn, self.scheduler_fn = optimizer, scheduler
        self.val_lanes = LaneLevelMetrics(scored=False)
        self.val_points = PointLevelMetrics() if point_metrics else None
        self._eval: list[dict[str, Any]] = []
        self.last_eval: dict[str, Any] = {}

    def _choose_trainable(self, scheme: str, lane_weight: float) -> None:
        """The scene encoder frozen; ALST frozen (`freeze`), LoRA'd (`lora`) or trained; all of ALST frozen when no
        loss reaches it."""
        self.encoder.requires_grad_(False)
        if scheme == "freeze":
            self.alst.requires_grad_(False)
        elif scheme == "lora":
            add_lora(self.alst, self.settings["lora"])
        if lane_weight == 0 and scheme != "freeze":  # "L_align only": no loss reaches ALST, so nothing of it trains
            log.info("FinetuneModule: lane_weight 0 (L_align only): ALST (and its LoRA) frozen, nothing reaches it")
            self.alst.requires_grad_(False)

    # ------------------------------------------------------------------ handoff
    def _from_checkpoint(
        self, path: str, preset: str | None, config: Any, point_heads: Any
    ) -> tuple[dict[str, torch.Tensor], ModelConfig, PointHeadsConfig | None, str]:
        """Read a PretrainModule checkpoint and check it against this run (module docstring): its weights, resolved
        model config, point-heads settings and preset name."""
        where = f"--model.init_args.pretrained {path}"
        ckpt = read_checkpoint(path, kind="pretrain", where=where, mmap=False)
        hp, state = ckpt["hyper_parameters"], ckpt["state_dict"]
        diffs = field_mismatches("bev", hp["bev"], asdict(self.bev))
        diffs += field_mismatches("tokenizer", hp["tokenizer"], self.tokenizer.options())
        given = overrides_dict(config)
        diffs += field_mismatches("config", {k: hp["config"][k] for k in given if k in hp["config"]}, given)
        if preset is not None and hp.get("preset") not in (None, preset):
            diffs.append(f"preset: checkpoint {hp.get('preset')!r}, command line {preset!r}")
        ph = hp.get("point_heads")
        if point_heads is not None:
            diffs += field_mismatches("point_heads", ph or {}, _plain_heads(point_heads))
            if ph is None:
                diffs.append("point_heads: checkpoint None (the paper's ALST), command line set")
        if diffs:
            raise CheckpointError(
                f"{where}: the pre-trained model does not fit this run:\n  " + "\n  ".join(diffs) + "\nFine-tune "
                "with the pre-training run's data settings (bev, tokenizer) and leave the model fields unset."
            )
        name = str(hp.get("preset") or "topogpt-tiny")
        cfg = self.resolve_config(name, dict(hp["config"]), strict=False)
        return state, cfg, None if ph is None else PointHeadsConfig(**ph), name

    def train(self, mode: bool = True) -> FinetuneModule:
        """The frozen scene encoder stays in eval mode."""
        super().train(mode)
        self.encoder.eval()
        return self

    # ------------------------------------------------------------------ a checkpoint that stands alone
    @staticmethod
    def standalone_hparams(hparams: dict[str, Any]) -> dict[str, Any]:
        """The hyper-parameters that rebuild this module from its own weights: `pretrained` and the backbone's initial
        `weights` are None (every weight is in the checkpoint); the architecture is the resolved one. Of `{}`: just
        those two, the overrides the CLI applies when it restores a fine-tuning checkpoint."""
        hp = dict(hparams)
        hp["pretrained"] = None
        hp["bev_encoder"] = {**dict(hp.get("bev_encoder") or {}), "weights": None}
        return hp

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Save the standalone hyper-parameters (module docstring) and where the starting weights came from."""
        checkpoint["hyper_parameters"] = self.standalone_hparams(checkpoint.get("hyper_parameters") or {})
        checkpoint["pretrained_from"] = self.pretrained_from

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """A fine-tuning checkpoint is restored (resume, validate, predict): its weights replace the starting ones."""
        self._restored = True
        self.pretrained_from = checkpoint.get("pretrained_from", self.pretrained_from)

    def on_fit_start(self) -> None:
        """Refuse to fine-tune an ALST that holds no pre-trained weights (no `pretrained`, nothing restored)."""
        if self.has_target and self.pretrained_from is None and not self._restored:
            raise ValueError(
                f"FinetuneModule: scheme {self.hparams.scheme!r} fine-tunes a pre-trained ALST: set "
                "--model.init_args.pretrained <PretrainModule checkpoint> (only scheme 'scratch' trains without one), "
                "or resume a fine-tuning run with --ckpt_path"
            )

    def hub_config(self) -> dict[str, Any]:  # noqa: D102 - LaneModule
        return self.standalone_hparams(super().hub_config())

    # ------------------------------------------------------------------ core
    def _check_batch(self, batch: dict[str, Any], target: bool = True) -> None:
        """Camera fields present; with `target` (training, validation) also `tokens` and `raster` (the GT raster)."""
        lacking = [k for k in CAMERA_FIELDS if k not in batch]
        if lacking:
            raise ValueError(
                f"FinetuneModule: batch lacks camera field(s) {lacking} (has {sorted(batch)}): fine-tuning needs "
                "camera batches; give the DataModule a rig (CarlaDataModule --data.init_args.sensors ..., "
                "configs/finetune/carla_tiny.yaml) or use OpenLaneV2DataModule"
            )
        if not target:
            return
        for key in ("tokens", "raster"):
            if key not in batch:
                raise ValueError(f"FinetuneModule: batch lacks field {key!r} (has {sorted(batch)})")

    def bev_tokens(self, batch: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor]:
        """Camera fields -> (x0 (B, N, D) BEV tokens, (B, C, Y, X) BEV feature map)."""
        out = self.bev_encoder(batch["images"], batch["intrinsics"], batch["cam_to_ego"], batch.get("image_hw"))
        return out["tokens"], out["bev"]

    def losses(self, batch: dict[str, Any], train: bool = False) -> dict[str, torch.Tensor]:
        """The weighted "loss" and its parts ("lane", "flow", "align", "cosine", "height"), "logits" / "valid".

        In training (`train`) only the parts with a weight > 0 are computed (a row of Table 4 computes its own losses);
        validation computes L_align and L_lane whatever the weights, so every row reports them.
        """
        self._check_batch(batch)
        h = self.hparams
        x0, bev = self.bev_tokens(batch)
        x_bev = self.adapter(x0)  # (B, N, D): the unrolled Euler steps
        out: dict[str, torch.Tensor] = {}
        loss = x_bev.new_zeros(())
        if self.has_target:
            with torch.no_grad():
                x1, _ = self.encoder(batch["raster"])  # the GT raster (B, 2, Y, X) -> (B, N, D), the frozen target
            x1 = x1.to(x_bev.dtype)
            out["cosine"] = token_cosine(x_bev.detach(), x1)
            if h.align_weight > 0 or not train:  # validation reports it whatever the row trains with
                out["align"] = F.mse_loss(x_bev.float(), x1.float())
                loss = loss + h.align_weight * out["align"]
            if h.flow_weight > 0 and self.adapter.config.steps > 0:
                out["flow"] = self.adapter.flow_loss(x0, x1)
                loss = loss + h.flow_weight * out["flow"]
        tokens = batch["tokens"]
        if h.lane_weight > 0 or not train:
            target, valid = self.scored_positions(batch)
            logits = self.alst(x_bev, tokens[:, :-1], self.model_config.scene_grid, select=valid)  # (S, V)
            out["lane"] = token_loss(logits, target[valid], self.bev)
            out["logits"], out["valid"] = logits, valid
            if h.lane_weight > 0:
                loss = loss + h.lane_weight * out["lane"]
        if self.height_head is not None:
            z = height_loss(self.height_head, bev, batch.get("graph"), train)
            if z is not None:
                out["height"] = z
                loss = loss + self.settings["height"].weight * z
        out["loss"] = loss
        return out

    # ------------------------------------------------------------------ steps
    def training_step(self, batch: dict[str, Any], batch_idx: int) -> torch.Tensor:
        out = self.losses(batch, train=True)
        b = batch["tokens"].shape[0]
        self.log("train/loss", out["loss"], prog_bar=True, batch_size=b)
        for key in ("lane", "flow", "align", "cosine", "height"):
            if key in out:
                self.log(f"train/{key}", out[key], batch_size=b, prog_bar=key == "lane")
        return out["loss"]

    def validation_step(self, batch: dict[str, Any], batch_idx: int, dataloader_idx: int = 0) -> torch.Tensor:
        out = self.losses(batch)
        b = batch["tokens"].shape[0]
        logits, valid = out["logits"], out["valid"]
        acc = self.token_accuracy(logits, batch["tokens"][:, 1:], valid)
        self.log("val/loss", out["lane"], prog_bar=True, batch_size=b, sync_dist=True)
        self.log("val/token_acc", acc, batch_size=b, sync_dist=True)
        for key in ("align", "cosine", "flow", "height"):
            if key in out:
                self.log(f"val/{key}", out[key], batch_size=b, sync_dist=True)
        if self.eval_epoch() and dataloader_idx == 0 and "graph" in batch:
            for i, g in enumerate(batch["graph"]):
                if len(self._eval) >= self.hparams.num_eval_samples:
                    break
                self._eval.append({k: _row(batch, k, i) for k in (*CAMERA_FIELDS, "image_hw", "raster") if k in batch})
                self._eval[-1]["graph"] = g
        return out["loss"]

    def decode_collected(self, samples: list[dict]) -> tuple[list[LaneGraph], list[LaneGraph], list[np.ndarray]]:
        """Camera samples -> greedy decodes from their cameras, GT graphs, GT rasters."""
        stacked = {k: torch.stack([e[k] for e in samples]) for k in samples[0] if k != "graph"}
        preds = self.predict_graphs(stacked, [e["graph"].name for e in samples])
        return preds, [e["graph"] for e in samples], [e["raster"].float().cpu().numpy() for e in samples]

    # ------------------------------------------------------------------ inference
    @torch.no_grad()
    def predict_graphs(self, batch: dict[str, Any], names: list[str] | None = None) -> list[LaneGraph]:
        """Camera fields of B frames -> B LaneGraphs (scores = lane confidence, z per `height`), in chunks."""
        value = self.settings["height"].value

        def decode(s: int, e: int) -> list[LaneGraph]:
            chunk = {k: v[s:e].to(self.device) for k, v in batch.items() if torch.is_tensor(v)}
            x0, bev = self.bev_tokens(chunk)
            res = generate(
                self.alst, self.adapter(x0), self.model_config.scene_grid, self.tokenizer,
                constraints=self.decode_constraints,
            )  # fmt: skip
            lifted = [lift_lanes(g, self.height_head, value, bev[j : j + 1]) for j, g in enumerate(res.graphs)]
            return [g if names is None else g.replace(name=names[s + j]) for j, g in enumerate(lifted)]

        return self.in_chunks(batch["images"].shape[0], decode)

    def predict_step(self, batch: dict[str, Any], batch_idx: int, dataloader_idx: int = 0) -> list[LaneGraph]:
        """Predicted LaneGraphs of the batch's frames, named after them (`scene_id`)."""
        self._check_batch(batch, target=False)
        return self.predict_graphs(batch, batch.get("scene_id"))


def _config(cls: type, value: Any) -> Any:
    """A part's config from itself, a dict of its fields (a YAML's, a checkpoint's) or None (the defaults)."""
    return value if isinstance(value, cls) else cls(**(value or {}))


def _check_scheme(scheme: str, flow_weight: float, align_weight: float, lane_weight: float) -> None:
    if scheme not in SCHEMES:
        raise ValueError(f"FinetuneModule: scheme must be one of {SCHEMES}, got {scheme!r}")
    for name, w in (("flow_weight", flow_weight), ("align_weight", align_weight), ("lane_weight", lane_weight)):
        if not (w >= 0 and np.isfinite(w)):
            raise ValueError(f"FinetuneModule: {name} must be a finite number >= 0, got {w}")
    if scheme == "scratch" and lane_weight == 0:
        raise ValueError(
            "FinetuneModule: scheme 'scratch' has no pre-trained flow target, so L_lane alone trains: lane_weight "
            "must be > 0"
        )
    if flow_weight == align_weight == lane_weight == 0:
        raise ValueError("FinetuneModule: flow_weight, align_weight and lane_weight are all 0: nothing trains")


def _prefixed(state: dict[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    return {k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)}


def _plain_heads(value: Any) -> dict[str, Any]:
    return asdict(value) if isinstance(value, PointHeadsConfig) else dict(value)


def _row(batch: dict[str, Any], key: str, i: int) -> torch.Tensor:
    return batch[key][i].detach().cpu()
