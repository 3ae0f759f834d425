"""What the pre-training and the fine-tuning modules share: scoring decoded graphs, logging images, optimisation.

`LaneModule` is a LightningModule base with
- `score_decoded(preds, gts, rasters)`: the paper's lane-level metrics (`LaneLevelMetrics`, OpenLane-V2 semantics,
  synced across DDP ranks) and, where the module has them, the point-level metrics (`PointLevelMetrics`) of greedy
  decodes against their GT graphs, logged as `val/<metric>` with `val/lane_f1` (harmonic mean of M-P and M-R) and
  `val/gen_lanes_per_scene`, plus a GT-vs-generated picture (`log_image`);
- the scene and the architecture: `setup_scene(bev, tokenizer)` (the BEV grid and the tokenizer, linked from the
  DataModule), `resolve_config(preset, overrides)` (the preset with the data's fields), `record_architecture(...)`
  (the resolved model as plain hyper-parameters, what a checkpoint rebuilds from);
- teacher forcing and decoding: `scored_positions(batch)` (the targets the loss scores), `token_accuracy(...)`,
  `in_chunks(n, decode)` (decoding `eval_batch_size` rows at a time, in eval mode);
- `eval_epoch()`: whether this validation epoch decodes (every `eval_every_n_epochs`, never in the sanity check);
- `configure_optimizers()`: the `optimizer` / `scheduler` callables over the trainable parameters, weight decay on
  matrices only (`param_groups`), the `WarmupCosineLR` ending at the run's last optimizer step;
- the Hugging Face layout (`huggingface_hub.PyTorchModelHubMixin`): `module.save_pretrained(dir)` writes
  `config.json` (`hub_config()`: the hyper-parameters that rebuild the module, JSON) and `model.safetensors` (every
  weight), plus a model card; `FinetuneModule.from_pretrained(dir)` (or a Hub repo id, where there is internet)
  rebuilds the module from the config and loads the weights strictly from `model.safetensors`, never from a pickle,
  so loading a shared model runs no code of its. `push_to_hub` shares it.

Subclasses set `self.bev`, `self.val_lanes`, optionally `self.val_points`, `self.optimizer_fn`, `self.scheduler_fn`
and have `eval_every_n_epochs` and `num_log_images` among their hyper-parameters.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable
from dataclasses import asdict
from typing import Any

import cv2
import lightning as L
import numpy as np
import torch
from huggingface_hub import PyTorchModelHubMixin

from topogpt.config import DATA_FIELDS, ModelConfig
from topogpt.data.scene.bev import BEVGrid
from topogpt.data.scene.lane_graph import LaneGraph
from topogpt.data.scene.tokenizer import TokenizerConfig
from topogpt.lightning.schedule import WarmupCosineLR
from topogpt.viz import render_comparison

LANE_SCORES = ("M-P", "M-R", "M-T", "P@1.0", "R@1.0")


def param_groups(named: list[tuple[str, int]]) -> list[list[str]]:
    """(name, ndim) of the trainable parameters, in order -> [decayed names, not decayed names]: weight decay
    applies to matrices only, never to the token embeddings (`wte*`) or the null tokens."""
    decay = [n for n, nd in named if nd >= 2 and "wte" not in n and "null_tokens" not in n]
    keep = set(decay)
    return [decay, [n for n, _ in named if n not in keep]]


HUB_WEIGHTS = "model.safetensors"
"""The weights file of a `save_pretrained` folder (the only one `from_pretrained` reads)."""


class LaneModule(
    L.LightningModule,
    PyTorchModelHubMixin,
    library_name="topogpt",
    license="apache-2.0",
    tags=["lane-topology", "autonomous-driving", "openlane-v2"],
):
    """Shared validation scoring, image logging, optimisation and the Hugging Face layout (module docstring)."""

    # ------------------------------------------------------------------ the scene and the architecture
    def setup_scene(self, bev: Any, tokenizer: TokenizerConfig | dict[str, Any] | None) -> None:
        """`self.bev` and `self.tokenizer` from the (DataModule-linked) BEV grid and tokenizer options."""
        self.bev = BEVGrid.coerce(bev)
        self.tokenizer = TokenizerConfig.coerce(tokenizer).build(self.bev)

    def resolve_config(self, preset: str, given: dict[str, Any], strict: bool = True) -> ModelConfig:
        """The preset with the `given` overrides and the data's fields (vocabulary, sequence length, raster size).

        `strict`: a data field among `given` must equal the data's (else a ValueError names it); otherwise it is
        dropped (a checkpoint's config, resolved on the same data).
        """
        data = {"vocab_size": self.tokenizer.vocab_size, "block_size": self.tokenizer.max_length}
        data["raster_size"] = self.bev.raster_size
        for k in DATA_FIELDS:
            if strict and k in given and tuple(np.atleast_1d(given[k])) != tuple(np.atleast_1d(data[k])):
                raise ValueError(
                    f"{type(self).__name__}: model config {k}={given[k]} but the BEV grid and tokenizer give {data[k]} "
                    "(set bev / tokenizer instead: the model follows them)"
                )
        given = {k: v for k, v in given.items() if k not in DATA_FIELDS}
        return ModelConfig.from_name(preset, **{**given, **data})

    def record_architecture(self, config: ModelConfig, point_heads: Any, **extra: Any) -> None:
        """The resolved architecture as plain hyper-parameters (hparams.yaml, checkpoints): the model config without
        the data's fields, the point-heads settings, the BEV grid, the tokenizer options, and `extra`."""
        self.hparams.update(
            config={k: v for k, v in config.to_dict().items() if k not in DATA_FIELDS},
            point_heads=None if point_heads is None else asdict(point_heads),
            bev=asdict(self.bev),
            tokenizer=self.tokenizer.options(),
            **extra,
        )

    # ------------------------------------------------------------------ teacher forcing and decoding
    def scored_positions(self, batch: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor]:
        """(target (B, T-1), valid (B, T-1)): the next tokens of `batch["tokens"]` and which of them the loss
        scores (not PAD, and inside `token_mask` where the batch has one)."""
        target = batch["tokens"][:, 1:]
        valid = target != self.tokenizer.pad_id
        if "token_mask" in batch:
            valid &= batch["token_mask"][:, 1:].bool()
        return target, valid

    @staticmethod
    def token_accuracy(logits: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """Share of the scored positions whose arg-max logit is the target ((S, V) logits of the `valid` ones)."""
        return (logits.argmax(-1) == target[valid]).sum().float() / valid.sum().clamp(min=1)

    def in_chunks(self, n: int, decode: Callable[[int, int], list[LaneGraph]]) -> list[LaneGraph]:
        """`decode(start, stop)` over rows 0..n in chunks of `eval_batch_size`, in eval mode (restored after)."""
        out: list[LaneGraph] = []
        bs = max(1, self.hparams.eval_batch_size)
        was_training = self.training
        self.eval()
        try:
            for s in range(0, n, bs):
                out.extend(decode(s, min(s + bs, n)))
        finally:
            self.train(was_training)
        return out

    # ------------------------------------------------------------------ the Hugging Face layout
    def hub_config(self) -> dict[str, Any]:
        """The hyper-parameters that rebuild this module, as JSON (`config.json`), with its class path."""
        hp = {k: v for k, v in dict(self.hparams).items() if not k.startswith("_")}
        cls = type(self)
        return {**json.loads(json.dumps(hp, default=_plain)), "_class_path": f"{cls.__module__}.{cls.__name__}"}

    def save_pretrained(self, save_directory: str | os.PathLike, *, config: dict | None = None, **kwargs: Any) -> Any:
        """Write `config.json` (`hub_config()` unless given), `model.safetensors` and a model card to a folder."""
        return super().save_pretrained(save_directory, config=config or self.hub_config(), **kwargs)

    @classmethod
    def _from_pretrained(
        cls,
        *,
        model_id: str,
        revision: str | None,
        cache_dir: Any,
        force_download: bool,
        local_files_only: bool,
        token: Any,
        map_location: str = "cpu",
        strict: bool = True,
        **model_kwargs: Any,
    ) -> Any:
        """The module built from `config.json`, its weights loaded strictly from `model.safetensors` alone."""
        if os.path.isdir(model_id):
            weights = os.path.join(model_id, HUB_WEIGHTS)
            if not os.path.isfile(weights):
                raise FileNotFoundError(
                    f"{model_id}: no {HUB_WEIGHTS} (a folder written by save_pretrained holds config.json and "
                    f"{HUB_WEIGHTS}; pickled weights are not read)"
                )
        else:
            from huggingface_hub import hf_hub_download

            weights = hf_hub_download(
                repo_id=model_id, filename=HUB_WEIGHTS, revision=revision, cache_dir=cache_dir,
                force_download=force_download, token=token, local_files_only=local_files_only,
            )  # fmt: skip
        model = cls(**model_kwargs)
        return cls._load_as_safetensor(model, weights, map_location, strict)

    def eval_epoch(self) -> bool:
        """Whether this validation epoch greedy-decodes its fixed subset."""
        n = self.hparams.eval_every_n_epochs
        trainer = self._trainer
        if n <= 0 or (trainer is not None and trainer.sanity_checking):
            return False
        return (self.current_epoch + 1) % n == 0

    # ------------------------------------------------------------------ validation decoding
    def on_validation_epoch_start(self) -> None:
        self._eval = []

    def on_validation_epoch_end(self) -> None:
        """Decode the samples `validation_step` collected in `self._eval` (`decode_collected`) and score them."""
        if not self.eval_epoch() or self.hparams.num_eval_samples <= 0:
            return
        if not self._eval and (self._trainer is None or self.trainer.world_size == 1):
            return  # nothing decoded (no `graph` in the batches); under DDP the ranks still meet in `compute`
        # every rank decodes its own subset; the metric pools them (a collective: every rank gets here)
        preds, gts, rasters = self.decode_collected(self._eval) if self._eval else ([], [], [])
        self._eval = []
        self.score_decoded(preds, gts, rasters)

    def decode_collected(self, samples: list[Any]) -> tuple[list[LaneGraph], list[LaneGraph], list[np.ndarray]]:
        """The collected validation samples -> (decoded graphs, GT graphs, (2, Y, X) GT rasters)."""
        raise NotImplementedError

    def score_decoded(self, preds: list[LaneGraph], gts: list[LaneGraph], rasters: list[Any]) -> dict[str, float]:
        """Score this rank's decodes (every rank must call it: the metrics sync), log the scores and a picture."""
        self.val_lanes.update(preds, gts)
        scores = {k: float(v) for k, v in self.val_lanes.compute().items() if v.ndim == 0}
        self.val_lanes.reset()
        p, r = scores["M-P"], scores["M-R"]
        scores["lane_f1"] = 2 * p * r / (p + r) if p + r > 0 else 0.0
        names = [*LANE_SCORES, "lane_f1"]
        val_points = getattr(self, "val_points", None)  # a Metric module where the subclass has one
        if val_points is not None:
            val_points.update(preds, gts)
            points = {k: float(v) for k, v in val_points.compute().items()}
            val_points.reset()
            scores.update(points)
            names += [k for k, v in points.items() if math.isfinite(v)]
        for key in names:
            self.log(f"val/{key}", scores[key], sync_dist=True)
        per_scene = sum(g.num_lanes for g in preds) / max(1, len(preds))
        self.log("val/gen_lanes_per_scene", float(per_scene), sync_dist=True)
        n = min(self.hparams.num_log_images, len(preds))
        image = None
        if n:
            image = np.concatenate(
                [render_comparison(np.asarray(rasters[i], np.float32), gts[i], preds[i], self.bev) for i in range(n)]
            )
            self.log_image("val/samples", image)
        self.last_eval = {"scores": scores, "preds": preds, "gts": gts, "image": image}
        return scores

    def log_image(self, key: str, image: np.ndarray) -> None:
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

    # ------------------------------------------------------------------ optimisation
    def _schedule_end(self) -> int:
        """The run's optimizer steps (`trainer.max_steps`, else max_epochs x batches per epoch): the cosine's end."""
        try:
            steps = float(self.trainer.estimated_stepping_batches)
        except Exception as err:  # noqa: BLE001 - Lightning raises for data without a length
            steps, why = -1.0, f" ({err})"
        else:
            why = ""
        if not math.isfinite(steps) or steps <= 0:
            raise ValueError(
                f"WarmupCosineLR: the run's length is unknown{why} (estimated_stepping_batches={steps:g}): set "
                "trainer.max_steps, or trainer.max_epochs with training data of a known length, or the scheduler's "
                "max_steps"
            )
        return int(steps)

    def configure_optimizers(self):
        params = dict(self.named_parameters())
        names = param_groups([(n, p.ndim) for n, p in params.items() if p.requires_grad])
        groups = [
            {"params": [params[n] for n in names[0]]},
            {"params": [params[n] for n in names[1]], "weight_decay": 0.0},
        ]
        optimizer = self.optimizer_fn(groups)
        scheduler = self.scheduler_fn(optimizer)
        if isinstance(scheduler, WarmupCosineLR) and scheduler.max_steps is None and self._trainer is not None:
            scheduler.set_max_steps_from_trainer(self._schedule_end())
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}


def _plain(value: Any) -> Any:
    """JSON for the values hyper-parameters hold besides plain data (tuples serialise as lists already)."""
    if hasattr(value, "item") and getattr(value, "ndim", None) == 0:
        return value.item()
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    raise TypeError(f"hyper-parameter value {value!r} ({type(value).__name__}) is not JSON")
