"""LightningCLI entry point: `python cli.py fit --config configs/pretrain/carla_tiny.yaml`.

Models and DataModules are chosen by class path (subclass modes), so one command line pre-trains on
any source (`--data CarlaDataModule`, `--data AV2DataModule`, `--data OpenLaneV2DataModule`, ...). The data side
owns the BEV grid (box, raster size, point bins) and the tokenizer options; both are linked to the model, which
derives its vocabulary, sequence length and raster size from them, so the two cannot disagree.
`cli_main(args)` runs the same CLI from tests and notebooks
(a list of strings or a dict).

bf16 on CPUs: `trainer.precision: bf16-mixed` (the CARLA main job) is only fast where oneDNN has native
bf16 kernels (AVX512-BF16 / AMX; 1.3x a fp32 step of the main job on the project's Xeon). On a CPU-only run whose CPU
lacks them, the CLI warns and trains in fp32 instead of emulating bf16 slowly.

`--ckpt_path`: the command line says what the model is, and the checkpoint must be that model. LightningCLI's own
step (`LightningCLI._parse_ckpt_path`) reads the file without a word about what is wrong with it (a text file fails
with `KeyError: 101`) and puts the checkpoint's hyper-parameters over the model's init args, so
`--model.init_args.config.n_embd=64` with a checkpoint of width 32 trained at 32 silently. TopoGPTCLI does not
merge them (a command line without the run's model settings does not pick them up from the checkpoint: give the
run's config). It reads a local checkpoint file with `topogpt.checkpoints.load_checkpoint` before anything is built
(weights_only: a text file, a truncated one or one whose pickle would run code is refused, naming the file), and
before fit / validate / test / predict compares it with the model the command line built (`check_model_matches`):
each architecture field that differs is named with both values. `last` / `hpc` / `best` / `registry:...` and
remote URLs stay Lightning's to resolve; `last` is checked too where it finds a local file.

A FinetuneModule checkpoint stands alone: its architecture (preset, config, point heads) and every weight are in it.
With `--ckpt_path` naming one (fit to resume, validate, test, predict) and a FinetuneModule on the command line, the
CLI takes the model fields the command line leaves unset from the checkpoint, and sets `pretrained` and
`bev_encoder.weights` to None: the starting weights are the checkpoint's, so the pre-training file and the backbone's
ImageNet weights are not read (and need not exist). Fields the command line does set are compared as always.
"""

from __future__ import annotations

import logging
import os
import sys
import traceback
import warnings
from pathlib import Path
from typing import Any

import lightning as L
import torch
from lightning.pytorch.callbacks import ModelCheckpoint, OnExceptionCheckpoint
from lightning.pytorch.cli import LightningCLI

import topogpt.data.batches.datamodule  # noqa: F401 - registers the sources' DataModules by short name (--data CarlaDataModule)
import topogpt.data.openlanev2.datamodule  # noqa: F401 - and OpenLaneV2DataModule
from topogpt.checkpoints import CheckpointError, check_model_matches, is_finetune_checkpoint, load_checkpoint

log = logging.getLogger(__name__)

FINETUNE_CLASS = "topogpt.lightning.finetune.FinetuneModule"
ARCHITECTURE = ("preset", "config", "point_heads")
"""The FinetuneModule fields a standalone checkpoint supplies where the command line leaves them unset."""

SHARDED_MARKERS = (".metadata", "meta.pt", "latest", "checkpoint")
"""What a directory `ckpt_path` of a sharded checkpoint holds (torch.distributed.checkpoint, DeepSpeed)."""

CKPT_KEYWORDS = ("last", "hpc", "best")
"""`ckpt_path` values Lightning resolves itself (and `registry` / `registry:<name>`, the model registry's)."""


class TopoGPTCLI(LightningCLI):
    """LightningCLI with the data -> model links of topogpt."""

    def add_arguments_to_parser(self, parser) -> None:  # noqa: D102
        # The data owns the scene geometry; the model gets the same BEV grid and tokenizer (it derives its
        # vocabulary, sequence length and raster size from them), so the two cannot disagree.
        parser.link_arguments("data.init_args.bev", "model.init_args.bev", apply_on="parse")
        parser.link_arguments("data.init_args.tokenizer", "model.init_args.tokenizer", apply_on="parse")

    def instantiate_classes(self) -> None:
        """LightningCLI's, with the error an init of ours raised shown first, not under jsonargparse's wrapper (its
        "Does not validate against any of the Union subtypes" ends in a dump of the whole namespace)."""
        try:
            super().instantiate_classes()
        except ValueError as e:
            own = own_error(e)
            if own is None:
                raise
            print(f"error: {own}", file=sys.stderr)
            raise own from None

    def before_instantiate_classes(self) -> None:  # noqa: D102
        cfg = self.config[self.subcommand] if self.subcommand else self.config
        cpu_bf16_fallback(cfg.trainer)

    def _parse_ckpt_path(self) -> None:
        # Replaces LightningCLI's (see the module docstring): the command line builds the model, and a local
        # checkpoint file is refused here, before anything is built, when it is not a safe, readable checkpoint.
        subcommand = self.config.get("subcommand")
        if subcommand:
            path = local_ckpt_path(self.config[subcommand].get("ckpt_path"))
            if path is not None:
                self.restore_finetuned(subcommand, load_checkpoint(path), path)

    def restore_finetuned(self, subcommand: str, ckpt: dict[str, Any], path: Path) -> None:
        """A FinetuneModule built to load a FinetuneModule checkpoint takes its architecture from it and reads no
        starting weights (module docstring)."""
        model = self.config[subcommand].get("model")
        if model is None or model.get("class_path") != FINETUNE_CLASS or not is_finetune_checkpoint(ckpt):
            return
        from topogpt.lightning.finetune import FinetuneModule  # here only: pre-training runs need none of it

        init, hp = model.get("init_args") or {}, ckpt["hyper_parameters"]
        if init.get("pretrained"):
            log.info("--ckpt_path %s: every weight comes from it; pretrained %s is not read", path, init["pretrained"])
        restore = FinetuneModule.standalone_hparams({})  # the init args that name starting weights, unset
        restore |= {k: hp[k] for k in ARCHITECTURE if init.get(k) is None and k in hp}
        cfg = {subcommand: {"model": {"class_path": FINETUNE_CLASS, "init_args": restore}}}
        self.config = self.parser.parse_object(cfg, self.config)

    def before_fit(self) -> None:  # noqa: D102
        self.check_ckpt_path("fit")

    def before_validate(self) -> None:  # noqa: D102
        self.check_ckpt_path("validate")

    def before_test(self) -> None:  # noqa: D102
        self.check_ckpt_path("test")

    def before_predict(self) -> None:  # noqa: D102
        self.check_ckpt_path("predict")

    def check_ckpt_path(self, subcommand: str) -> None:
        """Refuse a `--ckpt_path` checkpoint whose model is not the instantiated one (`check_model_matches`)."""
        given = self.config_init[subcommand].get("ckpt_path")
        path = last_checkpoint(self.trainer) if given == "last" else local_ckpt_path(given)
        if path is not None:
            where = f"--ckpt_path {given} ({path})" if given == "last" else f"--ckpt_path {path}"
            check_model_matches(load_checkpoint(path), self.model, where)


def local_ckpt_path(ckpt_path: Any) -> Path | None:
    """The local file a `ckpt_path` names, or None for none, Lightning's keywords, remote URLs and sharded
    checkpoints (a directory of torch.distributed.checkpoint or DeepSpeed): those are left to Lightning. A local path
    that does not exist is returned (and refused by `load_checkpoint`).

    Raises:
        CheckpointError: a directory that is no sharded checkpoint (naming the checkpoint files in it).
    """
    if ckpt_path is None or ckpt_path == "":
        return None
    text = os.fspath(ckpt_path)
    if text in CKPT_KEYWORDS or text.startswith("registry") or "://" in text:
        return None
    path = Path(text)
    if not path.is_dir():
        return path
    if any((path / m).exists() for m in SHARDED_MARKERS):
        return None
    found = sorted(str(f) for f in path.rglob("*.ckpt"))
    raise CheckpointError(
        f"--ckpt_path {path}: a directory, not a checkpoint file; give one of its checkpoints"
        + (f", e.g. {', '.join(found[:3])}" if found else " (it holds no .ckpt file)")
    )


def own_error(e: BaseException) -> BaseException | None:
    """The error one of topogpt's classes raised while jsonargparse instantiated it: the deepest cause under
    jsonargparse's wrapper that was raised in topogpt's code; None when there is none (jsonargparse's own error)."""
    causes: list[BaseException] = []
    cause = e.__cause__ or e.__context__
    while cause is not None and cause not in causes:
        causes.append(cause)
        cause = cause.__cause__ or cause.__context__
    for cause in reversed(causes):
        frames = traceback.extract_tb(cause.__traceback__)
        if any(f"{os.sep}topogpt{os.sep}" in f.filename and not f.filename.endswith("cli.py") for f in frames):
            return cause
    return None


def last_checkpoint(trainer: L.Trainer) -> Path | None:
    """The local file `ckpt_path="last"` resumes, found as Lightning finds it (the newest `last*.ckpt` of the
    ModelCheckpoint callbacks' directories, or an OnExceptionCheckpoint file); None when there is none."""
    candidates: set[str] = set()
    try:
        for cb in trainer.checkpoint_callbacks:
            if isinstance(cb, ModelCheckpoint):
                candidates |= cb._find_last_checkpoints(trainer)  # Lightning's own search (private; see except)
    except Exception:  # noqa: BLE001 - not found by this Lightning version: leave "last" to Lightning alone
        return None
    candidates |= {str(cb.ckpt_path) for cb in trainer.callbacks if isinstance(cb, OnExceptionCheckpoint)}
    files = [Path(c) for c in candidates if "://" not in c and Path(c).is_file()]
    return max(files, key=lambda p: p.stat().st_mtime) if files else None


def native_cpu_bf16() -> bool:
    """Whether oneDNN has native bf16 kernels on this CPU (AVX512-BF16 / AMX)."""
    return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())


def cpu_bf16_fallback(trainer_cfg: Any) -> bool:
    """Switch a CPU-only bf16 precision to "32-true" (with a warning) where the CPU has no native bf16.

    Args:
        trainer_cfg: the parsed `trainer` namespace (changed in place).

    Returns:
        True when the precision was changed.
    """
    precision = str(trainer_cfg.get("precision") or "")
    accelerator = str(trainer_cfg.get("accelerator") or "auto")
    on_cpu = accelerator == "cpu" or (accelerator == "auto" and not torch.cuda.is_available())
    if "bf16" not in precision or not on_cpu or native_cpu_bf16():
        return False
    warnings.warn(
        f"trainer.precision={precision!r} on a CPU without native bf16 (AVX512-BF16 / AMX): training in fp32 instead",
        stacklevel=2,
    )
    trainer_cfg.precision = "32-true"
    return True


def cli_main(args: list[str] | dict[str, Any] | None = None, run: bool = True) -> TopoGPTCLI:
    """Build (and by default run) the CLI; `args` as for LightningCLI (None: sys.argv).

    With run=True the first argument is the subcommand (`fit`, `validate`, `predict`, ...); with
    run=False there is none: the model, data and trainer are only instantiated (`cli.model`, ...).
    """
    return TopoGPTCLI(
        L.LightningModule,
        L.LightningDataModule,
        subclass_mode_model=True,
        subclass_mode_data=True,
        args=args,
        run=run,
        save_config_kwargs={"overwrite": True},
        parser_kwargs={"default_env": False},
    )


def main() -> None:
    """Console entry point."""
    cli_main()


if __name__ == "__main__":
    main()
