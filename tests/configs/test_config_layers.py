"""The configs in layers: a setting written in one fragment, which the files that share it name, resolves the same in
each of them. Three ways of naming one (jsonargparse's): a nested key whose value is a file (`bev:`,
`trainer:`), and a run file that includes another (`config:`, first, then dotted keys)."""

import pytest
import yaml
from jsonargparse import strip_meta

from tests.configs.test_configs_parse import BASE, CONFIGS, FT_BASE, FT_TINY, _parse
from topogpt.data.scene.bev import BEVGrid
from topogpt.data.scene.tokenizer import TokenizerConfig

BOX = CONFIGS / "data" / "bev" / "carla_half.yaml"
TOKENS = CONFIGS / "data" / "tokenizer" / "carla_half.yaml"
HALF_BOX = {  # file -> where its `data.init_args` sit in it
    "data/carla_half.yaml": ("init_args",),
    "data/carla_half_cameras.yaml": ("init_args",),
    "finetune/predict_carla_A.yaml": ("data", "init_args"),
    "finetune/predict_carla_B.yaml": ("data", "init_args"),
}
PRETRAINED = ["--model.init_args.pretrained=runs/pretrain_paper.ckpt"]
GPU = CONFIGS / "trainer" / "gpu.yaml"


def _raw(rel: str, *keys: str):
    node = yaml.safe_load((CONFIGS / rel).read_text())
    for key in keys:
        node = node[key]
    return node


def _flat(cfg) -> dict:
    """Dotted keys -> values, without the `config` lists and `__path__` marks (which name the files read)."""
    out = {}

    def walk(node, prefix):
        if isinstance(node, dict):
            for key, value in node.items():
                if key != "config":
                    walk(value, f"{prefix}{key}.")
        else:
            out[prefix[:-1]] = node

    walk(strip_meta(cfg).as_dict(), "")
    return out


@pytest.mark.parametrize("rel", HALF_BOX)
def test_the_half_box_is_named_not_copied(rel):
    init = _raw(rel, *HALF_BOX[rel])
    assert ((CONFIGS / rel).parent / init["bev"]).resolve() == BOX
    assert ((CONFIGS / rel).parent / init["tokenizer"]).resolve() == TOKENS
    text = (CONFIGS / rel).read_text()
    assert "-26.0" not in text and "max_lanes" not in text  # nowhere else: the box and the tokenizer have one owner


def test_every_half_box_run_resolves_the_same_box_and_tokenizer():
    runs = {
        "pretrain main job": (BASE, CONFIGS / "pretrain" / "carla_tiny.yaml"),
        "finetune main job": (FT_BASE, FT_TINY),
        **{f"predict {s}": (FT_BASE, FT_TINY, CONFIGS / "finetune" / f"predict_carla_{s}.yaml") for s in "AB"},
    }
    box = BEVGrid(**yaml.safe_load(BOX.read_text()))
    tokenizer = TokenizerConfig(**yaml.safe_load(TOKENS.read_text()))
    for name, files in runs.items():
        cfg = _parse(*files, extra=PRETRAINED if files[0] == FT_BASE else [])
        init = cfg.data.init_args
        assert BEVGrid.coerce(strip_meta(init.bev).as_dict()) == box, name
        assert TokenizerConfig(**strip_meta(init.tokenizer).as_dict()) == tokenizer, name
        assert strip_meta(cfg.model.init_args.tokenizer) == strip_meta(init.tokenizer), name  # linked


def test_a_data_file_finds_its_box_from_any_working_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the fragment's path is relative to the file that names it, not to the cwd
    cfg = _parse(BASE, CONFIGS / "pretrain" / "paper.yaml", extra=["--data", str(CONFIGS / "data/carla_half.yaml")])
    assert tuple(cfg.data.init_args.bev.x_range) == (-26.0, 26.0)
    assert cfg.model.init_args.bev == cfg.data.init_args.bev  # linked as always


def test_both_base_files_name_one_logging_fragment():
    logging = CONFIGS / "trainer" / "logging" / "base.yaml"
    for stage in ("pretrain", "finetune"):
        assert (CONFIGS / stage / _raw(f"{stage}/base.yaml", "trainer")).resolve() == logging
    pre = _parse(BASE, CONFIGS / "pretrain" / "carla_tiny.yaml").trainer
    ft = _parse(FT_BASE, FT_TINY, extra=PRETRAINED).trainer
    assert pre.callbacks == ft.callbacks and pre.logger == ft.logger and len(pre.callbacks) == 4
    assert [c.class_path.rsplit(".", 1)[1] for c in pre.logger] == ["WandbLogger", "CSVLogger"]
    assert [c.class_path.rsplit(".", 1)[1] for c in pre.callbacks] == [
        "ModelCheckpoint", "LearningRateMonitor", "RichProgressBar", "ReleaseHostMemory"
    ]  # fmt: skip


def test_openlanev2_b_is_subset_a_with_three_settings_changed():
    assert next(iter(_raw("finetune/openlanev2_B.yaml"))) == "config"  # included first, so B's keys win
    a = _flat(_parse(FT_BASE, CONFIGS / "finetune" / "openlanev2_A.yaml", GPU, extra=PRETRAINED))
    b = _flat(_parse(FT_BASE, CONFIGS / "finetune" / "openlanev2_B.yaml", GPU, extra=PRETRAINED))
    assert a.keys() == b.keys()
    changed = {k: (a[k], b[k]) for k in a if a[k] != b[k]}
    assert changed == {
        "model.init_args.height.mode": ("head", "constant"),
        "model.init_args.height.value": (-0.33, 0.0),
        "data.init_args.subset": ("A", "B"),
    }


def test_the_rehearsal_trainer_replaces_only_its_own_keys():
    rehearse = yaml.safe_load((CONFIGS / "rehearse" / "trainer.yaml").read_text())
    for stage in ("pretrain", "finetune"):
        assert _raw(f"rehearse/{stage}.yaml", "trainer") == "trainer.yaml"
    paper = (BASE, CONFIGS / "pretrain" / "paper.yaml", CONFIGS / "pretrain" / "S.yaml", GPU)
    run = strip_meta(_parse(*paper).trainer).as_dict()
    rehearsed = strip_meta(_parse(*paper, CONFIGS / "rehearse" / "pretrain.yaml").trainer).as_dict()
    assert {k: rehearsed[k] for k in rehearse} == rehearse
    kept = run.keys() - rehearse.keys()
    assert {k: rehearsed[k] for k in kept} == {k: run[k] for k in kept}  # e.g. gpu.yaml's clipping, the loggers
    assert rehearsed["gradient_clip_val"] == 1.0 and len(rehearsed["logger"]) == 2


def test_the_longer_main_job_says_its_step_count():
    main = _parse(BASE, CONFIGS / "pretrain" / "carla_tiny.yaml").trainer
    x4 = _parse(BASE, CONFIGS / "pretrain" / "carla_tiny.yaml", CONFIGS / "experiment" / "carla_tiny_x4.yaml").trainer
    comment = " ".join(line for line in (CONFIGS / "experiment" / "carla_tiny_x4.yaml").read_text().splitlines()[:2])
    assert f"{x4.max_steps:,} steps ({x4.max_steps / main.max_steps:g} times its {main.max_steps:,}" in comment
    assert f"every {x4.val_check_interval:,} steps" in comment
