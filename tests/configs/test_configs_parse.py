"""Every shipped YAML parses with the CLI it is written for (nothing is fitted)."""

from pathlib import Path

import pytest
import yaml

from topogpt.cli import TopoGPTCLI, cli_main
from topogpt.config import ModelConfig

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = ROOT / "configs"
BASE = CONFIGS / "pretrain" / "base.yaml"
RUNS = sorted(p for p in (CONFIGS / "pretrain").glob("*.yaml") if p.name != "base.yaml")
PAPER = [p for p in RUNS if p.stem in ("S", "M", "L")]


class ParseOnlyCLI(TopoGPTCLI):
    """Parses and links, instantiates nothing (GPU trainer fragments parse on a CPU machine)."""

    def instantiate_classes(self) -> None:
        pass


def _parse(*files: Path, extra: list[str] | None = None):
    import lightning as L

    from topogpt.data.datamodule import LaneGraphDataModule

    args = [a for f in files for a in ("--config", str(f))] + (extra or [])
    cli = ParseOnlyCLI(
        L.LightningModule, LaneGraphDataModule, subclass_mode_model=True, subclass_mode_data=True, args=args, run=False
    )
    return cli.config


def test_every_config_is_covered_by_a_test():
    covered = {
        BASE,
        *RUNS,
        CONFIGS / "debug" / "tiny.yaml",
        *CONFIGS.glob("trainer/*.yaml"),
        *CONFIGS.glob("sweeps/*.yaml"),
    }
    covered |= set(CONFIGS.glob("data/*.yaml"))  # prepare configs: tests/unit/data/test_prepare.py
    assert set(CONFIGS.rglob("*.yaml")) == covered


@pytest.mark.parametrize("run", RUNS, ids=lambda p: p.stem)
def test_pretrain_runs_parse(run):
    cfg = _parse(BASE, run)
    assert cfg.model.class_path == "topogpt.lightning.pretrain.PretrainModule"
    assert cfg.data.class_path.startswith("topogpt.data.datamodule.")


@pytest.mark.parametrize("trainer", sorted(CONFIGS.glob("trainer/*.yaml")), ids=lambda p: p.stem)
def test_trainer_fragments_parse(trainer):
    cfg = _parse(BASE, CONFIGS / "pretrain" / "carla_tiny.yaml", trainer)
    assert cfg.trainer.accelerator in ("cpu", "gpu")


def test_longer_main_job_appends_its_checkpoints_and_stretches_the_schedule():
    main = _parse(BASE, CONFIGS / "pretrain" / "carla_tiny.yaml")
    x4 = _parse(BASE, CONFIGS / "pretrain" / "carla_tiny.yaml", CONFIGS / "trainer" / "carla_tiny_x4.yaml")
    assert x4.trainer.callbacks[:-1] == main.trainer.callbacks  # base.yaml's callbacks kept, one appended
    assert x4.trainer.callbacks[-1].init_args.every_n_train_steps == 3000
    sched, main_sched = x4.model.init_args.scheduler.init_args, main.model.init_args.scheduler.init_args
    assert sched.max_steps == x4.trainer.max_steps == 12000
    assert sched.warmup_steps == main_sched.warmup_steps


@pytest.mark.parametrize("run", PAPER, ids=lambda p: p.stem)
def test_paper_model_blocks_equal_the_presets(run):
    block = yaml.safe_load(run.read_text())["model"]["init_args"]["config"]
    preset = ModelConfig.from_name(block["name"])
    assert ModelConfig(**block).to_dict() == preset.to_dict()


def test_links_carry_tokenizer_settings_to_the_model():
    cfg = _parse(BASE, CONFIGS / "debug" / "tiny.yaml")
    assert cfg.model.init_args.tokenizer == cfg.data.init_args.tokenizer == {"max_lanes": 60}


def test_debug_config_instantiates_with_linked_sizes():
    cli = cli_main(["--config", str(BASE), "--config", str(CONFIGS / "debug" / "tiny.yaml")], run=False)
    model, data = cli.model, cli.datamodule
    assert model.model_config.vocab_size == data.vocab_size == 4 + 64 * 64
    assert model.model_config.block_size == data.max_length == 2 + 5 * 60
    assert model.model_config.raster_size == data.raster_size


def test_main_job_ranges_match_the_scenes_it_prepares():
    """The main job's tokenizer and raster cover the BEV range its prepare config cuts scenes at."""
    from topogpt.data.prepare import parse_config

    d = _parse(BASE, CONFIGS / "pretrain" / "carla_tiny.yaml").data.init_args
    scene = parse_config(["--config", str(ROOT / d.prepare_config)]).scene
    assert (tuple(d.tokenizer["x_range"]), tuple(d.tokenizer["y_range"])) == (scene.x_range, scene.y_range)
    assert (tuple(d.raster["x_range"]), tuple(d.raster["y_range"])) == (scene.x_range, scene.y_range)
    assert scene.max_lanes <= d.tokenizer["max_lanes"]
    assert Path(d.data_dir).name == Path(parse_config(["--config", str(ROOT / d.prepare_config)]).output_dir).name
