"""LightningCLI entry point: `python cli.py fit --config configs/pretrain/carla_tiny.yaml`.

Models and DataModules are chosen by class path (subclass modes), so one command line pre-trains on
any source (`--data CarlaDataModule`, `--data AV2DataModule`, ...). The data side owns the
BEV grid (box, raster size, point bins) and the tokenizer options; both are linked to the model, which
derives its vocabulary, sequence length and raster size from them, so the two cannot disagree.
`cli_main(args)` runs the same CLI from tests and notebooks
(a list of strings or a dict).

bf16 on CPUs: `trainer.precision: bf16-mixed` (the CARLA main job) is only fast where oneDNN has native
bf16 kernels (AVX512-BF16 / AMX; 1.3x a fp32 step of the main job on the project's Xeon). On a CPU-only run whose CPU
lacks them, the CLI warns and trains in fp32 instead of emulating bf16 slowly.
"""

from __future__ import annotations

import warnings
from typing import Any

import lightning as L
import torch
from lightning.pytorch.cli import LightningCLI

from topogpt.data.datamodule import LaneGraphDataModule


class TopoGPTCLI(LightningCLI):
    """LightningCLI with the data -> model links of topogpt."""

    def add_arguments_to_parser(self, parser) -> None:  # noqa: D102
        # The data owns the scene geometry; the model gets the same BEV grid and tokenizer (it derives its
        # vocabulary, sequence length and raster size from them), so the two cannot disagree.
        parser.link_arguments("data.init_args.bev", "model.init_args.bev", apply_on="parse")
        parser.link_arguments("data.init_args.tokenizer", "model.init_args.tokenizer", apply_on="parse")

    def before_instantiate_classes(self) -> None:  # noqa: D102
        cfg = self.config[self.subcommand] if self.subcommand else self.config
        cpu_bf16_fallback(cfg.trainer)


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
        LaneGraphDataModule,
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
