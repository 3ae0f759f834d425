"""Expand a sweep file into `cli.py` command lines, or convert it into a W&B sweep configuration.

A sweep file (`configs/sweeps/*.yaml`) lists base configs and a search space over dotted CLI keys:

    configs: [configs/pretrain/base.yaml, configs/pretrain/carla_tiny.yaml]
    method: grid            # grid | random | bayes (random / bayes only for W&B)
    metric: {name: val/loss, goal: minimize}
    parameters:
      data.init_args.augment: {values: ["{}", "null"]}

Without a W&B server, the grid runs here, one point after another:

    python scripts/sweep.py configs/sweeps/pretrain_ablations.yaml           # print the grid's commands
    python scripts/sweep.py configs/sweeps/pretrain_ablations.yaml --run     # run them

With one, the file converts into a W&B sweep configuration (everything but `configs`, plus `program`, `project`
and a `command` that runs `fit` on the base configs), which an agent runs from the repository root:

    python scripts/sweep.py configs/sweeps/pretrain_ablations.yaml --wandb sweep.yaml
    wandb sweep sweep.yaml                  # prints the sweep's <entity/project/id>
    wandb agent <entity/project/id>         # each run: python cli.py fit --config ... --key=value ...

The agent passes parameters as `--key=value` after the base configs, formatted as `grid` formats them, so a grid
that parses here parses under an agent; its runs log online to the sweep (`topogpt.lightning.loggers.WandbLogger`).
"""

from __future__ import annotations

import argparse
import itertools
import re
import shlex
import subprocess
import sys
from pathlib import Path
from typing import Any

import yaml

# The W&B sweep configuration format (docs.wandb.ai "Sweep configuration options"; the JSON schema of the
# wandb/sweeps package, src/sweeps/config/schema.json, which `wandb sweep` applies on the server).
WANDB_KEYS = {
    "apiVersion", "kind", "controller", "description", "program", "job", "docker_image_uri", "entity", "project",
    "method", "command", "name", "run_cap", "metric", "early_terminate", "parameters",
}  # fmt: skip
WANDB_METHODS = ("grid", "random", "bayes", "custom")
WANDB_METRIC_KEYS = {"name", "goal", "target", "impute", "impute_while_running"}
WANDB_DISTRIBUTIONS = {
    "constant", "categorical", "categorical_w_probabilities", "int_uniform", "uniform", "q_uniform", "log_uniform",
    "log_uniform_values", "q_log_uniform", "q_log_uniform_values", "inv_log_uniform", "inv_log_uniform_values",
    "normal", "q_normal", "log_normal", "q_log_normal", "beta", "q_beta",
}  # fmt: skip
WANDB_PARAM_KEYS = {"values", "value", "probabilities", "distribution", "min", "max", "mu", "sigma", "q", "a", "b"}
WANDB_PARAM_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_.-]*$")
GRID_DISTRIBUTIONS = {"constant", "categorical", "int_uniform", "q_uniform"}  # what W&B's grid search enumerates


def load_sweep(path: str | Path) -> dict[str, Any]:
    """Read and check a sweep file."""
    spec = yaml.safe_load(Path(path).read_text())
    if not isinstance(spec, dict) or "parameters" not in spec or "configs" not in spec:
        raise ValueError(f"sweep {path}: needs 'configs' and 'parameters' keys")
    for key, p in spec["parameters"].items():
        if not isinstance(p, dict) or not ({"values", "value"} & set(p) or {"min", "max"} <= set(p)):
            raise ValueError(f"sweep {path}: parameter {key!r} needs 'values', 'value' or 'min'/'max'")
    return spec


def _arg(key: str, value: Any) -> str:
    return f"--{key}={value}"  # as the W&B agent formats `${args}` (sweeps.utils.create_sweep_command_args)


def grid(spec: dict[str, Any]) -> list[list[str]]:
    """The argument lists of a grid sweep (ranges contribute their min and max)."""
    axes = []
    for key, p in spec["parameters"].items():
        if "values" in p:
            values = p["values"]
        else:
            values = [p["value"]] if "value" in p else [p["min"], p["max"]]
        axes.append([_arg(key, v) for v in values])
    return [list(combo) for combo in itertools.product(*axes)]


def commands(spec: dict[str, Any], subcommand: str = "fit") -> list[list[str]]:
    """Full `python cli.py fit --config ... --key=value ...` command lines of the grid."""
    base = [sys.executable, spec.get("program", "cli.py"), subcommand]
    for cfg in spec["configs"]:
        base += ["--config", cfg]
    return [base + args for args in grid(spec)]


def _logger_project(configs: list[str], root: Path) -> str | None:
    """The `project` of the last W&B logger among the base configs' `trainer.logger` blocks (None if none); a
    `trainer` or `logger` given as a file (a fragment, relative to the file that names it) is read there."""
    project = None
    for cfg in configs:
        path = root / cfg
        trainer = _fragment((yaml.safe_load(path.read_text()) or {}).get("trainer"), path) if path.exists() else None
        loggers = _fragment((trainer or {}).get("logger"), path)
        for logger in loggers if isinstance(loggers, list) else [loggers] if isinstance(loggers, dict) else []:
            if str(logger.get("class_path", "")).endswith("WandbLogger"):
                project = (logger.get("init_args") or {}).get("project", project)
    return project


def _fragment(value: Any, including: Path) -> Any:
    """`value`, or the YAML file it names (a path relative to the including file, as jsonargparse reads it)."""
    if isinstance(value, str) and value.endswith((".yaml", ".yml")) and (including.parent / value).is_file():
        return yaml.safe_load((including.parent / value).read_text())
    return value


def wandb_config(spec: dict[str, Any], subcommand: str = "fit", root: str | Path = ".") -> dict[str, Any]:
    """The W&B sweep configuration of a sweep file: an agent runs `python cli.py <subcommand> --config ... ${args}`.

    `project` defaults to the base configs' W&B logger project (root: where the config paths start), so the sweep
    and its runs land where the other runs of these configs do.
    """
    cmd = ["${env}", "${interpreter}", "${program}", subcommand]
    for cfg in spec["configs"]:
        cmd += ["--config", cfg]
    out: dict[str, Any] = {"program": spec.get("program", "cli.py"), "command": cmd + ["${args}"]}
    project = spec.get("project") or _logger_project(spec["configs"], Path(root))
    if project:
        out["project"] = project
    out["method"] = spec.get("method", "grid")
    out.update({k: v for k, v in spec.items() if k not in ("configs", *out)})
    return out


def _param_violations(name: str, p: Any, method: str) -> list[str]:
    where = f"parameters.{name}"
    if not WANDB_PARAM_NAME.match(str(name)):
        return [f"{where}: name must match {WANDB_PARAM_NAME.pattern}"]
    if not isinstance(p, dict):
        return [f"{where}: must be a mapping"]
    if "parameters" in p:  # nested parameters
        if set(p) != {"parameters"} or not isinstance(p["parameters"], dict) or not p["parameters"]:
            return [f"{where}: a nested parameter has only a non-empty 'parameters' mapping"]
        return [v for k, q in p["parameters"].items() for v in _param_violations(f"{name}.{k}", q, method)]
    bad = []
    if extra := set(p) - WANDB_PARAM_KEYS:
        bad.append(f"{where}: unknown keys {sorted(extra)}")
    dist = p.get("distribution")
    if dist is not None and dist not in WANDB_DISTRIBUTIONS:
        bad.append(f"{where}: unknown distribution {dist!r}")
    if "values" in p and (not isinstance(p["values"], list) or not p["values"]):
        bad.append(f"{where}: 'values' must be a non-empty list")
    if ("min" in p) != ("max" in p):
        bad.append(f"{where}: 'min' and 'max' go together")
    for k in ("min", "max"):
        if k in p and (isinstance(p[k], bool) or not isinstance(p[k], int | float)):
            bad.append(f"{where}: '{k}' must be a number")
    if not ({"values", "value", "distribution"} & set(p) or {"min", "max"} <= set(p)):
        bad.append(f"{where}: needs 'values', 'value', 'min'/'max' or a 'distribution'")
    if dist is None:  # W&B infers it: values -> categorical, value -> constant, int min/max -> int_uniform
        if "values" in p:
            dist = "categorical"
        elif "value" in p:
            dist = "constant"
        elif all(isinstance(p.get(k), int) for k in ("min", "max")):
            dist = "int_uniform"
        else:
            dist = "uniform"
    if method == "grid" and dist not in GRID_DISTRIBUTIONS:
        bad.append(f"{where}: grid search enumerates only {sorted(GRID_DISTRIBUTIONS)}, not {dist}")
    return bad


def wandb_violations(cfg: dict[str, Any]) -> list[str]:
    """What keeps `cfg` from being a valid W&B sweep configuration (documented format); [] if nothing.

    Checks the keys, `method`, `metric`, `program` / `command` and every parameter against the documented
    format (the `WANDB_*` tables above), and that a grid enumerates only discrete parameters.
    """
    if not isinstance(cfg, dict):
        return ["a sweep configuration is a mapping"]
    bad = [f"unknown key {k!r}" for k in sorted(set(cfg) - WANDB_KEYS)]
    bad += [f"missing key {k!r}" for k in ("method", "parameters") if k not in cfg]
    method = cfg.get("method")
    if "method" in cfg and method not in WANDB_METHODS:
        bad.append(f"method {method!r} not one of {WANDB_METHODS}")
    metric = cfg.get("metric")
    if metric is not None:
        if not isinstance(metric, dict) or not isinstance(metric.get("name"), str):
            bad.append("metric needs a 'name' (a string)")
        else:
            bad += [f"metric: unknown key {k!r}" for k in sorted(set(metric) - WANDB_METRIC_KEYS)]
            if metric.get("goal", "minimize") not in ("minimize", "maximize"):
                bad.append(f"metric goal {metric['goal']!r} not minimize / maximize")
    elif method == "bayes":
        bad.append("bayes search needs a metric")
    if "program" in cfg and not isinstance(cfg["program"], str):
        bad.append("program must be a string")
    command = cfg.get("command", [])
    if not isinstance(command, list) or not all(isinstance(c, str) for c in command):
        bad.append("command must be a list of strings")
    params = cfg.get("parameters")
    if "parameters" in cfg and (not isinstance(params, dict) or not params):
        bad.append("parameters must be a non-empty mapping")
    elif isinstance(params, dict):
        bad += [v for k, p in params.items() for v in _param_violations(k, p, str(method))]
    return bad


def main(argv: list[str] | None = None) -> None:
    """Command-line entry point."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("sweep")
    p.add_argument("--run", action="store_true", help="run every grid point, one after another")
    p.add_argument("--wandb", metavar="OUT", help="write the W&B sweep configuration to OUT ('-': print it)")
    args = p.parse_args(argv)
    spec = load_sweep(args.sweep)
    if args.wandb:
        cfg = wandb_config(spec)
        if bad := wandb_violations(cfg):
            raise SystemExit(f"{args.sweep}: not a valid W&B sweep configuration:\n  " + "\n  ".join(bad))
        text = yaml.safe_dump(cfg, sort_keys=False)
        if args.wandb == "-":
            print(text, end="")
            return
        Path(args.wandb).write_text(text)
        print(f"wrote {args.wandb}: `wandb sweep {args.wandb}`, then `wandb agent <entity/project/id>` here")
        return
    for cmd in commands(spec):
        print(shlex.join(cmd))
        if args.run:
            subprocess.run(cmd, check=True)


if __name__ == "__main__":
    main()
