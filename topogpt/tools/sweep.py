"""Expand a sweep file into `cli.py` command lines, or into a W&B sweep configuration.

A sweep file (`configs/sweeps/*.yaml`) lists base configs and a search space over dotted CLI keys:

    configs: [configs/pretrain/base.yaml, configs/pretrain/carla_tiny.yaml]
    method: grid            # grid | random | bayes (random / bayes only for W&B)
    metric: {name: val/loss, goal: minimize}
    parameters:
      data.init_args.augment: {values: ["{}", "null"]}

    python scripts/sweep.py configs/sweeps/pretrain_ablations.yaml           # print the grid's commands
    python scripts/sweep.py configs/sweeps/pretrain_ablations.yaml --run     # run them one after another
    python scripts/sweep.py configs/sweeps/pretrain_ablations.yaml --wandb sweep.yaml
    wandb sweep sweep.yaml && wandb agent <id>                             # needs a W&B server

W&B passes parameters as `--key=value` after the base configs, exactly like `commands` does, so a
grid that parses here parses under an agent.
"""

from __future__ import annotations

import argparse
import itertools
import shlex
import subprocess
import sys
from pathlib import Path
from typing import Any

import yaml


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
    return f"--{key}={value}"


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


def wandb_config(spec: dict[str, Any], subcommand: str = "fit") -> dict[str, Any]:
    """A W&B sweep configuration running `cli.py` with the base configs."""
    cmd = ["${env}", "${interpreter}", "${program}", subcommand]
    for cfg in spec["configs"]:
        cmd += ["--config", cfg]
    out = {k: v for k, v in spec.items() if k not in ("configs",)}
    out.setdefault("program", "cli.py")
    out.setdefault("method", "grid")
    out["command"] = cmd + ["${args}"]
    return out


def main(argv: list[str] | None = None) -> None:
    """Command-line entry point."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("sweep")
    p.add_argument("--run", action="store_true", help="run every grid point, one after another")
    p.add_argument("--wandb", metavar="OUT", help="write a W&B sweep configuration to OUT")
    args = p.parse_args(argv)
    spec = load_sweep(args.sweep)
    if args.wandb:
        Path(args.wandb).write_text(yaml.safe_dump(wandb_config(spec), sort_keys=False))
        print(f"wrote {args.wandb}: `wandb sweep {args.wandb}` then `wandb agent <sweep id>`")
        return
    for cmd in commands(spec):
        print(shlex.join(cmd))
        if args.run:
            subprocess.run(cmd, check=True)


if __name__ == "__main__":
    main()
