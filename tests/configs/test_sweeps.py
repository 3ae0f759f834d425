"""Every sweep parameter expands into a command line that LightningCLI parses, and every sweep file converts into a
valid W&B sweep configuration whose agent runs exactly those command lines."""

import itertools
import json

import pytest
import yaml

from tests.configs.test_configs_parse import ROOT, _parse
from topogpt.tools.sweep import commands, grid, load_sweep, main, wandb_config, wandb_violations

SWEEPS = sorted((ROOT / "configs" / "sweeps").glob("*.yaml"))


def _agent_command(wb, point):
    """The command `wandb agent` runs for one point of a sweep (wandb 0.31 `Agent._command_run`, not Windows).

    Macro expansion as the agent does it, with wandb's own `create_sweep_command` / `create_sweep_command_args`.
    """
    from wandb.sdk.launch.sweeps import utils

    sweep_vars = utils.create_sweep_command_args({"args": {k: {"value": v} for k, v in point.items()}})
    sweep_vars |= {"interpreter": ["python"], "program": [wb["program"]], "env": ["/usr/bin/env"]}
    out = []
    for c in utils.create_sweep_command(list(wb["command"])):
        out += (sweep_vars.get(c[2:-1]) or []) if c.startswith("${") and c.endswith("}") else [c]
    return out


def _points(wb):
    """The points of a W&B grid: every combination of the parameters' values."""
    keys = list(wb["parameters"])
    values = [p["values"] if "values" in p else [p["value"]] for p in wb["parameters"].values()]
    return [dict(zip(keys, combo, strict=True)) for combo in itertools.product(*values)]


def _paper_run(size):
    """A paper run as configs/pretrain/{S,M,L}.yaml say to launch it."""
    files = ("pretrain/base.yaml", "pretrain/paper.yaml", f"pretrain/{size}.yaml", "trainer/gpu.yaml")
    return _parse(*(ROOT / "configs" / f for f in files))


def _as_dict(cfg):
    cfg.pop("config", None)  # the config-file paths themselves
    return json.loads(json.dumps(cfg.as_dict(), sort_keys=True, default=str))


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
    main_job = _parse(*(ROOT / c for c in spec["configs"])).data.init_args  # "{}": what the main job trains with
    on = [c.data.init_args for c in cfgs if c.data.init_args.augment is not None]
    assert all(d.augment == main_job.augment for d in on) and main_job.augment is not None
    on = [c.data.init_args for c in cfgs if c.data.init_args.degradation is not None]
    assert all(d.degradation == main_job.degradation for d in on) and main_job.degradation is not None


def test_model_size_points_are_the_S_M_L_runs():
    spec = load_sweep(ROOT / "configs/sweeps/model_size.yaml")
    points = {a[-1]: _as_dict(_parse(*(ROOT / c for c in spec["configs"]), extra=a)) for a in grid(spec)}
    for size in ("S", "M", "L"):
        assert points[f"--model.init_args.preset=topogpt-{size.lower()}"] == _as_dict(_paper_run(size))


def test_data_scaling_is_the_S_run_at_each_fraction():
    spec = load_sweep(ROOT / "configs/sweeps/data_scaling.yaml")
    cfgs = {a[-1]: _parse(*(ROOT / c for c in spec["configs"]), extra=a) for a in grid(spec)}
    assert {c.data.init_args.data_fraction for c in cfgs.values()} == {0.1, 0.25, 0.5, 1.0}
    assert {c.model.init_args.preset for c in cfgs.values()} == {"topogpt-s"}
    assert _as_dict(cfgs["--data.init_args.data_fraction=1.0"]) == _as_dict(_paper_run("S"))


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
    wb = wandb_config(spec, root=ROOT)
    assert wb["command"][-1] == "${args}" and wb["parameters"] == spec["parameters"]


@pytest.mark.parametrize("path", SWEEPS, ids=lambda p: p.stem)
def test_every_sweep_converts_to_a_valid_wandb_sweep(path):
    spec = load_sweep(path)
    wb = wandb_config(spec, root=ROOT)
    assert wandb_violations(wb) == []
    assert yaml.safe_load(yaml.safe_dump(wb, sort_keys=False)) == wb  # what `--wandb OUT` writes reads back
    assert wb["program"] == "cli.py" and (ROOT / wb["program"]).is_file() and wb["project"] == "topogpt"
    assert {"method", "metric", "parameters", "command"} <= set(wb) and "configs" not in wb
    # keys both modules log: the validation cross-entropy, and the lane-level recall of the decoded subset
    assert wb["metric"] in ({"name": "val/loss", "goal": "minimize"}, {"name": "val/M-R", "goal": "maximize"})
    configs = [a for c in spec["configs"] for a in ("--config", c)]
    assert wb["command"] == ["${env}", "${interpreter}", "${program}", "fit", *configs, "${args}"]


@pytest.mark.parametrize("path", SWEEPS, ids=lambda p: p.stem)
def test_the_agent_runs_the_grid_commands(path):
    """`wandb agent` runs `python cli.py fit --config ... --key=value ...` with the grid's arguments (which parse)."""
    spec = load_sweep(path)
    wb = wandb_config(spec, root=ROOT)
    configs = [a for c in spec["configs"] for a in ("--config", c)]
    ran = [_agent_command(wb, p) for p in _points(wb)]
    assert ran == [["/usr/bin/env", "python", "cli.py", "fit", *configs, *args] for args in grid(spec)]


def test_wandb_sweeps_package_accepts_every_sweep():
    """wandb's own check (`wandb sweep --controller`), where wandb[sweeps] is installed."""
    sweeps = pytest.importorskip("sweeps", reason="wandb[sweeps] not installed; the documented format is checked above")
    for path in SWEEPS:
        assert sweeps.schema_violations_from_proposed_config(wandb_config(load_sweep(path), root=ROOT)) == [], path


GOOD = {"method": "bayes", "metric": {"name": "val/loss"}, "parameters": {"model.lr": {"min": 1e-5, "max": 1e-3}}}


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"configs": ["a.yaml"]}, "unknown key 'configs'"),
        ({"method": "grdi"}, "method 'grdi'"),
        ({"method": None}, "missing key 'method'"),
        ({"metric": {"name": "val/loss", "goal": "min"}}, "goal 'min'"),
        ({"metric": {"goal": "minimize"}}, "metric needs a 'name'"),
        ({"metric": None}, "bayes search needs a metric"),
        ({"method": "grid"}, "grid search enumerates only"),
        ({"parameters": {}}, "non-empty"),
        ({"parameters": {"model lr": {"values": [1]}}}, "name must match"),
        ({"parameters": {"lr": {"values": []}}}, "non-empty list"),
        ({"parameters": {"lr": {"vals": [1]}}}, "unknown keys ['vals']"),
        ({"parameters": {"lr": {"min": 1}}}, "'min' and 'max' go together"),
        ({"parameters": {"lr": {"distribution": "gauss"}}}, "unknown distribution 'gauss'"),
        ({"command": "python cli.py fit"}, "command must be a list"),
    ],
)
def test_wandb_violations_find_what_wandb_rejects(change, message):
    assert wandb_violations(GOOD) == []
    bad = {**GOOD, **change}
    bad = {k: v for k, v in bad.items() if v is not None}
    assert any(message in v for v in wandb_violations(bad)), wandb_violations(bad)


def test_main_writes_the_wandb_sweep_and_refuses_an_invalid_one(tmp_path, monkeypatch):
    monkeypatch.chdir(ROOT)
    out = tmp_path / "sweep.yaml"
    main(["configs/sweeps/model_size.yaml", "--wandb", str(out)])
    assert yaml.safe_load(out.read_text()) == wandb_config(load_sweep(ROOT / "configs/sweeps/model_size.yaml"))
    bad = tmp_path / "bad.yaml"
    bad.write_text("configs: [a.yaml]\nmethod: grid\nparameters:\n  lr: {min: 0.1, max: 0.5}\n")
    with pytest.raises(SystemExit, match="grid search enumerates only"):
        main([str(bad), "--wandb", str(tmp_path / "never.yaml")])
    assert not (tmp_path / "never.yaml").exists()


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
