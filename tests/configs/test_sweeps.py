"""Every sweep parameter expands into a command line that LightningCLI parses (W&B agents pass the same)."""

import json

import pytest

from tests.configs.test_configs_parse import ROOT, _parse
from topogpt.tools.sweep import commands, grid, load_sweep, wandb_config

SWEEPS = sorted((ROOT / "configs" / "sweeps").glob("*.yaml"))


@pytest.mark.parametrize("path", SWEEPS, ids=lambda p: p.stem)
def test_every_grid_point_parses(path):
    spec = load_sweep(path)
    points = grid(spec)
    assert len(points) >= 2
    seen = set()
    for args in points:
        cfg = _parse(*(ROOT / c for c in spec["configs"]), extra=args)
        cfg.pop("config", None)  # the config-file paths themselves
        seen.add(json.dumps(cfg.as_dict(), sort_keys=True, default=str))  # included files' paths as text
    assert len(seen) == len(points)  # every point is a different run


def test_ablation_grid_switches_augmentation_off():
    spec = load_sweep(ROOT / "configs/sweeps/pretrain_ablations.yaml")
    cfgs = [_parse(*(ROOT / c for c in spec["configs"]), extra=a) for a in grid(spec)]
    states = {(c.data.init_args.augment is None, c.data.init_args.degradation is None) for c in cfgs}
    assert states == {(False, False), (False, True), (True, False), (True, True)}


def test_lane_token_grid_reaches_the_tokenizer_of_data_and_model():
    spec = load_sweep(ROOT / "configs/sweeps/lane_tokens.yaml")
    cfgs = [_parse(*(ROOT / c for c in spec["configs"]), extra=a) for a in grid(spec)]
    keys = ("sort_key", "point_param", "point_order")
    settings = {tuple(c.data.init_args.tokenizer[k] for k in keys) for c in cfgs}
    assert settings == {
        (s, p, o) for s in ("extent", "start") for p in ("control", "on_curve") for o in ("paper", "ends_first")
    }
    assert all(c.model.init_args.tokenizer == c.data.init_args.tokenizer for c in cfgs)  # linked
    # the options merge into the main job's tokenizer (its lane cap stays) and leave its BEV grid alone
    for c in cfgs:
        assert c.data.init_args.tokenizer["max_lanes"] == 60 and tuple(c.data.init_args.bev.x_range) == (-26.0, 26.0)


def test_commands_and_wandb_config():
    spec = load_sweep(ROOT / "configs/sweeps/data_scaling.yaml")
    cmds = commands(spec)
    assert len(cmds) == 4 and cmds[0][1:3] == ["cli.py", "fit"] and cmds[0][-1] == "--data.init_args.data_fraction=0.1"
    wb = wandb_config(spec)
    assert wb["command"][-1] == "${args}" and wb["parameters"] == spec["parameters"]


def test_bad_sweep_file(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("configs: [a.yaml]\nparameters:\n  lr: 3\n")
    with pytest.raises(ValueError, match="parameter 'lr'"):
        load_sweep(p)


def test_cpu_prior_grid_reaches_the_encoder_and_the_loss():
    spec = load_sweep(ROOT / "configs/sweeps/cpu_prior.yaml")
    cfgs = [_parse(*(ROOT / c for c in spec["configs"]), extra=a) for a in grid(spec)]
    init = [c.model.init_args for c in cfgs]
    settings = {(len(m.config.encoder_channels), m.endpoint_loss_weight) for m in init}
    assert settings == {(n, w) for n in (3, 4) for w in (0.0, 0.5)}
    for c in cfgs:  # the rest of the main job's model stays
        assert c.model.init_args.point_heads.pointer_dim == 32 and c.model.init_args.config.n_embd == 128
