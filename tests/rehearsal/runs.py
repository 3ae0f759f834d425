"""What the rehearsal tier runs: every shipped run file and every sweep point, as shipped plus the rehearsal fragment.

A rehearsal is the command a run file's comment gives, `python cli.py fit --config <run files> ...`, with the
rehearsal fragment of its stage added after the run files (configs/rehearse/pretrain.yaml or finetune.yaml: sizes
only) and, for a sweep point, the point's arguments after that. Config paths are made absolute (the runs happen in a
workspace, tests/rehearsal/conftest.py), nothing else changes: relative data and checkpoint paths resolve in the
workspace. `RUNS` names the run files' rehearsals; `sweep_points()` expands every sweep file; `covered()` is every
config file some rehearsal (or the export / prepare fixtures) uses, which test_coverage.py compares with configs/.
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from topogpt.tools.sweep import grid, load_sweep

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = ROOT / "configs"
FRAGMENTS = {"pretrain": "configs/rehearse/pretrain.yaml", "finetune": "configs/rehearse/finetune.yaml"}
EXPORT_LIMIT = 12
"""Frames per split of the rehearsal's OpenLane-V2 exports (enough for two ranks x two batches of two)."""
EXPORT_SCALE = 0.125
"""The exports' image scale: a quarter of configs/export/*.yaml's 0.5 (the image sizes are the data's, not a run's)."""

GPU = "configs/trainer/gpu.yaml"
PAPER = ("configs/pretrain/base.yaml", "configs/pretrain/paper.yaml")
MAIN = ("configs/pretrain/base.yaml", "configs/pretrain/carla_tiny.yaml")
FT = "configs/finetune/base.yaml"


@dataclass(frozen=True)
class Run:
    """One rehearsal: the run files in launch order and the arguments their comment asks for."""

    configs: tuple[str, ...]
    args: tuple[str, ...] = ()
    subset: str = "A"
    """The OpenLane-V2 subset whose export the workspace's data/OpenLane-V2 holds."""
    files: tuple[str, ...] = field(default=())
    """Config files among `args` (e.g. `--data configs/data/carla.yaml`), for the coverage test."""

    @property
    def stage(self) -> str:
        return "finetune" if any(c.startswith("configs/finetune/") for c in self.configs) else "pretrain"

    def standalone(self, *configs: str) -> Run:
        """The run as its fine-tuned checkpoint is used: without `pretrained` (the checkpoint holds every weight),
        with `configs` (a predict config) added."""
        args = tuple(a for a in self.args if not a.startswith("--model.init_args.pretrained="))
        return Run((*self.configs, *configs), args, self.subset, self.files)

    def argv(self, subcommand: str = "fit", extra: tuple[str, ...] = ()) -> list[str]:
        """`cli.py` arguments: the run files, the fragment, the run's arguments, then `extra`."""
        files = [*self.configs, FRAGMENTS[self.stage]]
        configs = [a for c in files for a in ("--config", str(ROOT / c))]
        return [subcommand, *configs, *map(_absolute, self.args), *extra]


def _absolute(arg: str) -> str:
    """`--config=configs/...` / `configs/...` arguments point into the checkout; every other argument as it is."""
    key, sep, value = arg.partition("=")
    if sep and value.startswith("configs/"):
        return f"{key}={ROOT / value}"
    return str(ROOT / arg) if arg.startswith("configs/") else arg


PRETRAINED_MAIN = "--model.init_args.pretrained=runs/pretrain_main.ckpt"
PRETRAINED_PAPER = "--model.init_args.pretrained=runs/pretrain_paper.ckpt"
PRETRAINED_DEBUG = "--model.init_args.pretrained=runs/pretrain_debug.ckpt"
GEOGRAPHIC = (
    "--data.init_args.split_mode=geographic",
    "--data.init_args.region_size=100",
    "--data.init_args.region_margin=10",
)
"""The geographic split, its regions shrunk with the data: the export's 24 frames span 340 m, one 400 m region."""

RUNS: dict[str, Run] = {
    # pre-training: the paper's recipe at each size, on the mixture and (configs/data/carla.yaml) on CARLA
    **{f"pretrain:{s}": Run((*PAPER, f"configs/pretrain/{s}.yaml", GPU)) for s in ("S", "M", "L")},
    "pretrain:S_on_carla": Run(
        (*PAPER, "configs/pretrain/S.yaml", GPU),
        ("--data", "configs/data/carla.yaml"),
        files=("configs/data/carla.yaml",),
    ),
    "pretrain:main_job": Run(MAIN),
    "pretrain:main_job_x4": Run((*MAIN, "configs/experiment/carla_tiny_x4.yaml")),
    "pretrain:main_job_joints": Run((*MAIN, "configs/experiment/carla_tiny_joints.yaml")),
    "pretrain:main_job_fp32": Run((*MAIN, "configs/trainer/cpu.yaml")),
    "pretrain:debug": Run(("configs/pretrain/base.yaml", "configs/debug/tiny.yaml")),
    # fine-tuning: the CPU job, the debug run, the paper's OpenLane-V2 runs (official and geographic splits), and the
    # OpenLane-V2 runs on the export at the main job's box (predict_carla_*.yaml: its box and tokenizer)
    "finetune:carla_tiny": Run((FT, "configs/finetune/carla_tiny.yaml"), (PRETRAINED_MAIN,)),
    "finetune:debug": Run((FT, "configs/debug/finetune_tiny.yaml"), (PRETRAINED_DEBUG,)),
    **{
        f"finetune:openlanev2_{s}{'_geographic' if geo else ''}": Run(
            (FT, f"configs/finetune/openlanev2_{s}.yaml", GPU), (PRETRAINED_PAPER, *geo), subset=s
        )
        for s in ("A", "B")
        for geo in ((), GEOGRAPHIC)
    },
    **{
        f"finetune:openlanev2_{s}_carla_export": Run(
            (FT, f"configs/finetune/openlanev2_{s}.yaml", f"configs/finetune/predict_carla_{s}.yaml"),
            (PRETRAINED_MAIN,),
            subset=s,
        )
        for s in ("A", "B")
    },
}
"""The rehearsals of the run files (sweep points: `sweep_points`)."""

PREDICT: dict[str, tuple[str | None, str, str, tuple[str, ...]]] = {
    # fine-tuning rehearsal -> (predict config added to its run files, the submission it writes, the GT to score it
    # against, evaluate's frame option); predict_carla_*.yaml, where among the run files already, writes it itself
    **{
        f"finetune:openlanev2_{s}": (
            "configs/finetune/submission.yaml",
            "runs/submission.pkl",
            f"data/OpenLane-V2/data_dict_subset_{s}_val.pkl",
            (),
        )
        for s in "AB"
    },
    **{  # validation frames drawn from both official splits: the data root's GT, the predicted frames of it
        f"finetune:openlanev2_{s}_geographic": (
            "configs/finetune/submission.yaml", "runs/submission.pkl", "data/OpenLane-V2", ("--frames", "predicted")
        )
        for s in "AB"
    },
    **{
        f"finetune:openlanev2_{s}_carla_export": (
            None, f"runs/submission_carla_{s}.pkl", f"data/openlanev2_carla_{s}/data_dict_subset_{s}_val.pkl", ()
        )
        for s in "AB"
    },
    # the CPU job predicts subset A's export in scripts/whole_path.sh; here subset B's (six other cameras)
    "finetune:carla_tiny": (
        "configs/finetune/predict_carla_B.yaml", "runs/submission_carla_B.pkl",
        "data/openlanev2_carla_B/data_dict_subset_B_val.pkl", (),
    ),
}  # fmt: skip

SCRIPT_FILES = (  # what scripts/whole_path.sh runs (test_whole_path.py)
    *MAIN,
    FT,
    "configs/finetune/carla_tiny.yaml",
    "configs/finetune/predict_carla_A.yaml",
    "configs/export/carla_A.yaml",
)
FIXTURE_FILES = (  # what the fixtures prepare and export with (conftest.py, tests/integration/sources.py)
    *(f"configs/prepare/{s}.yaml" for s in ("av2", "nuplan", "waymo", "carla")),
    "configs/export/carla_A.yaml",
    "configs/export/carla_B.yaml",
)


def sweep_points() -> dict[str, Run]:
    """Every point of every sweep file, `sweep:<file>:<i>` (grid order)."""
    out = {}
    for path in sorted((CONFIGS / "sweeps").glob("*.yaml")):
        spec = load_sweep(path)
        subset = "B" if "openlanev2_B" in path.stem else "A"
        for i, args in enumerate(grid(spec)):
            out[f"sweep:{path.stem}:{i}"] = Run(tuple(spec["configs"]), tuple(args), subset=subset)
    return out


OPENLANEV2_POINTS = [name for name in sweep_points() if name.startswith("sweep:openlanev2_")]
"""The points of the OpenLane-V2 sweeps (Tables 3-5), rehearsed under two-rank DDP (test_ddp.py)."""


def point_settings(run: Run) -> dict[str, str]:
    """The model hyper-parameters a sweep point sets directly (`--model.init_args.<name>=<value>`), as strings."""
    out = {}
    for arg in run.args:
        key, _, value = arg.removeprefix("--").partition("=")
        if key.startswith("model.init_args.") and key.count(".") == 2 and key != "model.init_args.pretrained":
            out[key.rsplit(".", 1)[1]] = value
    return out


def covered() -> set[str]:
    """Every config file (relative to the checkout) that a rehearsal, the whole-path script or a fixture uses, with the
    files they include (`data: ../data/x.yaml`)."""
    files = set(FRAGMENTS.values()) | set(SCRIPT_FILES) | set(FIXTURE_FILES)
    files |= {config for config, *_ in PREDICT.values() if config}
    for run in (*RUNS.values(), *sweep_points().values()):
        files |= set(run.configs) | set(run.files)
        files |= {a.partition("=")[2] for a in run.args if a.startswith("--config=")}
    for sweep in (CONFIGS / "sweeps").glob("*.yaml"):
        files.add(str(sweep.relative_to(ROOT)))
    todo = list(files)
    while todo:  # included files
        path = ROOT / todo.pop()
        for ref in _included(path):
            rel = str(ref.relative_to(ROOT))
            if rel not in files:
                files.add(rel)
                todo.append(rel)
    return files


def _included(path: Path) -> list[Path]:
    def walk(node: Any) -> list[str]:
        if isinstance(node, dict):
            return [s for v in node.values() for s in walk(v)]
        if isinstance(node, list):
            return [s for v in node for s in walk(v)]
        return [node] if isinstance(node, str) and node.endswith(".yaml") else []

    if not path.is_file():
        return []
    refs = [(path.parent / s).resolve() for s in walk(yaml.safe_load(path.read_text()) or {})]
    return [r for r in refs if r.is_file() and r.is_relative_to(ROOT)]


# ---------------------------------------------------------------------------------------------- running
class Workspace:
    """A working directory whose `data/` and `runs/` link what the configs name (tests/rehearsal/conftest.py)."""

    def __init__(self, root: Path, links: dict[str, Path]) -> None:
        self.root = root
        for rel, target in links.items():
            (root / rel).parent.mkdir(parents=True, exist_ok=True)
            (root / rel).symlink_to(target)
        (root / "runs").mkdir(exist_ok=True)
        self._old: list[str] = []

    def __enter__(self) -> Workspace:
        self._old.append(os.getcwd())
        os.chdir(self.root)
        return self

    def __exit__(self, *exc: Any) -> None:
        os.chdir(self._old.pop())

    def newest_checkpoint(self) -> Path:
        """The newest checkpoint the runs of this workspace wrote (not the linked pre-training ones)."""
        found = [p for p in self.root.rglob("*.ckpt") if not p.is_symlink()]
        if not found:
            raise FileNotFoundError(f"{self.root}: no checkpoint written")
        return max(found, key=lambda p: p.stat().st_mtime_ns)


def rehearse(run: str | Run, subcommand: str = "fit", extra: tuple[str, ...] = ()) -> Any:
    """Run one rehearsal in the current working directory (a workspace), in this process; returns the CLI."""
    from topogpt.cli import cli_main

    run = RUNS[run] if isinstance(run, str) else run
    try:
        return cli_main(run.argv(subcommand, extra))
    finally:
        with contextlib.suppress(Exception):  # W&B keeps one run per process: end it, as a new process would
            import wandb

            if wandb.run is not None:
                wandb.finish()
