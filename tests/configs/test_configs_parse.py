"""Every shipped YAML parses with the CLI it is written for (nothing is fitted). That every one also runs is the
rehearsal tier's (tests/rehearsal/test_coverage.py)."""

from pathlib import Path

import pytest
import yaml
from jsonargparse import strip_meta

from topogpt.cli import TopoGPTCLI, cli_main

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

    args = [a for f in files for a in ("--config", str(f))] + (extra or [])
    kw = {"subclass_mode_model": True, "subclass_mode_data": True, "args": args, "run": False}
    cli = ParseOnlyCLI(L.LightningModule, L.LightningDataModule, **kw)
    return cli.config


def test_every_yaml_opens_with_a_comment_saying_what_it_is_for():
    for path in CONFIGS.rglob("*.yaml"):
        first = path.read_text().splitlines()[0]
        assert first.startswith("# ") and len(first) > 20, path


@pytest.mark.parametrize("run", [p for p in RUNS if p.stem not in ("S", "M", "L")], ids=lambda p: p.stem)
def test_pretrain_runs_parse(run):
    cfg = _parse(BASE, run)
    assert cfg.model.class_path == "topogpt.lightning.pretrain.PretrainModule"
    assert cfg.data.class_path.startswith("topogpt.data.batches.datamodule.")


@pytest.mark.parametrize("run", PAPER, ids=lambda p: p.stem)
def test_paper_sizes_name_their_preset_on_the_paper_recipe(run):
    cfg = _parse(BASE, CONFIGS / "pretrain" / "paper.yaml", run)
    m = cfg.model.init_args
    assert m.preset == f"topogpt-{run.stem.lower()}" and m.point_heads is None  # the paper's ALST
    assert m.config is None  # nothing overridden: the preset as it is
    assert m.optimizer.init_args.lr == 0.0003 and cfg.trainer.max_epochs == 16
    assert cfg.data.init_args.data_dir == ["data/av2", "data/nuplan", "data/waymo"]
    assert yaml.safe_load(run.read_text()) == {"model": {"init_args": {"preset": m.preset}}}  # nothing copied


@pytest.mark.parametrize("data", sorted(CONFIGS.glob("data/*.yaml")), ids=lambda p: p.stem)
def test_data_fragments_swap_into_a_run(data):
    cfg = _parse(BASE, CONFIGS / "pretrain" / "carla_tiny.yaml", extra=["--data", str(data)])
    assert cfg.data.init_args.data_dir == yaml.safe_load(data.read_text())["init_args"]["data_dir"]
    assert cfg.model.init_args.bev == cfg.data.init_args.bev  # linked, whichever data fragment


@pytest.mark.parametrize("trainer", sorted(CONFIGS.glob("trainer/*.yaml")), ids=lambda p: p.stem)
def test_trainer_fragments_parse(trainer):
    cfg = _parse(BASE, CONFIGS / "pretrain" / "carla_tiny.yaml", trainer)
    assert cfg.trainer.accelerator in ("cpu", "gpu")


def test_longer_main_job_appends_its_checkpoints_and_stretches_the_schedule():
    main = _parse(BASE, CONFIGS / "pretrain" / "carla_tiny.yaml")
    x4 = _parse(BASE, CONFIGS / "pretrain" / "carla_tiny.yaml", CONFIGS / "experiment" / "carla_tiny_x4.yaml")
    assert x4.trainer.callbacks[:-1] == main.trainer.callbacks  # base.yaml's callbacks kept, one appended
    assert x4.trainer.callbacks[-1].init_args.every_n_train_steps == 3000
    sched, main_sched = x4.model.init_args.scheduler.init_args, main.model.init_args.scheduler.init_args
    assert sched.max_steps is None and x4.trainer.max_steps == 12000  # the cosine ends at trainer.max_steps
    assert sched.warmup_steps == main_sched.warmup_steps
    assert x4.model == main.model and x4.data == main.data


def test_the_joints_variant_changes_only_the_joint_loss_weight_and_composes_with_the_longer_run():
    main = _parse(BASE, CONFIGS / "pretrain" / "carla_tiny.yaml")
    joints = _parse(BASE, CONFIGS / "pretrain" / "carla_tiny.yaml", CONFIGS / "experiment" / "carla_tiny_joints.yaml")
    assert main.model.init_args.joint_loss_weight == 1.0 and joints.model.init_args.joint_loss_weight == 4.0
    joints.model.init_args.joint_loss_weight = 1.0
    assert joints.model == main.model and joints.data == main.data and joints.trainer == main.trainer
    both = (CONFIGS / "experiment" / "carla_tiny_x4.yaml", CONFIGS / "experiment" / "carla_tiny_joints.yaml")
    long = _parse(BASE, CONFIGS / "pretrain" / "carla_tiny.yaml", *both)
    assert long.model.init_args.joint_loss_weight == 4.0 and long.trainer.max_steps == 12000


def test_links_carry_the_bev_grid_and_tokenizer_settings_to_the_model():
    cfg = _parse(BASE, CONFIGS / "debug" / "tiny.yaml")
    assert cfg.model.init_args.tokenizer == cfg.data.init_args.tokenizer  # a TokenizerConfig: the options given
    assert cfg.data.init_args.tokenizer.max_lanes == 60 and cfg.data.init_args.tokenizer.point_order == "paper"
    cfg = _parse(BASE, CONFIGS / "pretrain" / "carla_tiny.yaml")
    assert cfg.model.init_args.bev == cfg.data.init_args.bev
    assert tuple(cfg.data.init_args.bev.x_range) == (-26.0, 26.0)
    # the model's copy is a link target: the data's settings win over anything a run writes there
    other = _parse(BASE, CONFIGS / "pretrain" / "carla_tiny.yaml", extra=["--model.init_args.bev.x_range=[-52, 52]"])
    assert other.model.init_args.bev == cfg.data.init_args.bev


def test_debug_config_instantiates_with_sizes_from_the_data():
    cli = cli_main(["--config", str(BASE), "--config", str(CONFIGS / "debug" / "tiny.yaml")], run=False)
    model, data = cli.model, cli.datamodule
    assert model.bev == data.bev and model.tokenizer.options() == data.tokenizer.options()
    assert model.model_config.vocab_size == data.tokenizer.vocab_size == 4 + 64 * 64
    assert model.model_config.block_size == data.tokenizer.max_length == 2 + 5 * 60
    assert model.model_config.raster_size == data.bev.raster_size


def test_main_job_prepares_its_scenes_at_its_own_box(monkeypatch, tmp_path):
    """The main job's DataModule hands its BEV box and lane cap to the prepare run it starts."""
    import topogpt.data.maps.prepare as prepare

    d = cli_main(["--config", str(BASE), "--config", str(CONFIGS / "pretrain" / "carla_tiny.yaml")], run=False)
    dm = d.datamodule
    calls = []
    monkeypatch.setattr(prepare, "main", lambda argv, bev=None: calls.append((argv, bev)))
    dm.data_dirs = [str(tmp_path / "carla_half")]
    dm.prepare_data()
    ((argv, bev),) = calls
    scene = prepare.parse_config(argv, bev=bev).scene
    assert (scene.x_range, scene.y_range, scene.max_lanes) == ((-26.0, 26.0), (-16.0, 16.0), 60)
    assert prepare.parse_config(argv, bev=bev).output_dir == str(tmp_path / "carla_half")


FT_BASE = CONFIGS / "finetune" / "base.yaml"
FT_TINY = CONFIGS / "finetune" / "carla_tiny.yaml"


@pytest.mark.parametrize(
    "run", sorted(p for p in (CONFIGS / "finetune").glob("*.yaml") if p.name != "base.yaml"), ids=lambda p: p.stem
)
def test_finetune_runs_parse(run):
    files = (FT_BASE, FT_TINY, run) if run.stem.startswith("predict") else (FT_BASE, run)
    cfg = _parse(*files, extra=["--model.init_args.pretrained=runs/pretrain_main.ckpt"])
    assert cfg.model.class_path == "topogpt.lightning.finetune.FinetuneModule"
    assert cfg.model.init_args.bev == cfg.data.init_args.bev  # linked from the data
    assert cfg.model.init_args.tokenizer == cfg.data.init_args.tokenizer


def test_the_finetuning_data_has_the_pretraining_box_and_tokenizer():
    """The CPU fine-tuning job (and its predict config) read scenes of the pre-training main job's box."""
    pre = _parse(BASE, CONFIGS / "pretrain" / "carla_tiny.yaml").data.init_args
    ft = _parse(FT_BASE, FT_TINY).data.init_args
    pred = _parse(FT_BASE, FT_TINY, CONFIGS / "finetune" / "predict_carla_A.yaml").data.init_args
    for other in (ft, pred):  # the values: each names configs/data/bev/carla_half.yaml from its own folder
        assert strip_meta(other.bev) == strip_meta(pre.bev) and strip_meta(other.tokenizer) == strip_meta(pre.tokenizer)
    assert ft.data_dir == pre.data_dir and ft.degradation is None and ft.sensors.rig == "openlanev2_A"


def test_loss_fragments_set_only_their_switches():
    full = _parse(FT_BASE, FT_TINY).model.init_args
    for name, want in {
        "full": {},
        "no_flow": {"adapter.steps": 0},
        "align_only": {"lane_weight": 0.0},
        "lane_only": {"align_weight": 0.0},
    }.items():
        cfg = _parse(FT_BASE, FT_TINY, CONFIGS / "finetune" / "losses" / f"{name}.yaml").model.init_args
        for key in ("flow_weight", "align_weight", "lane_weight"):
            assert cfg[key] == want.get(key, 1.0), (name, key)
        assert cfg.adapter.steps == want.get("adapter.steps", full.adapter.steps)
        assert cfg.adapter.depth == full.adapter.depth and cfg.bev_encoder == full.bev_encoder  # the rest kept
