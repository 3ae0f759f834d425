"""LightningCLI entry point: `python cli.py fit --config configs/pretrain/carla_tiny.yaml`.

Models and DataModules are chosen by class path (subclass modes), so one command line pre-trains on
any source (`--data CarlaDataModule`, `--data AV2DataModule`, ...). The data side owns the
tokenizer and raster settings; the model's vocabulary, sequence length and raster size are linked
from it, so the two cannot disagree. `cli_main(args)` runs the same CLI from tests and notebooks
(a list of strings or a dict).
"""

from __future__ import annotations

from typing import Any

import lightning as L
from lightning.pytorch.cli import LightningCLI

from topogpt.data.datamodule import LaneGraphDataModule


class TopoGPTCLI(LightningCLI):
    """LightningCLI with the data -> model links of topogpt."""

    def add_arguments_to_parser(self, parser) -> None:  # noqa: D102
        parser.link_arguments("data.init_args.tokenizer", "model.init_args.tokenizer", apply_on="parse")
        parser.link_arguments("data.vocab_size", "model.init_args.config.vocab_size", apply_on="instantiate")
        parser.link_arguments("data.max_length", "model.init_args.config.block_size", apply_on="instantiate")
        parser.link_arguments("data.raster_size", "model.init_args.config.raster_size", apply_on="instantiate")
        parser.link_arguments("data.point_grid", "model.init_args.config.point_grid", apply_on="instantiate")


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
