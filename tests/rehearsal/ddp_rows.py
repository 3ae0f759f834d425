"""Run rehearsals under DDP, one process per rank: `python tests/rehearsal/ddp_rows.py WORKSPACES OUT ROW ...`
(WORKSPACES: the folder holding the `workspace` fixture's ws_A and ws_B).

Rank 0 is started by the test; Lightning's DDP launcher starts rank 1 with the same command line, and both ranks run
every row in turn, in one process group (Lightning reuses it from the second Trainer on). Each ROW is a sweep point
(`sweep:<file>:<i>`, tests/rehearsal/runs.py) rehearsed with configs/trainer/gpu.yaml's strategy on
`--trainer.devices=2`, in WORKSPACES/ws_<its subset>; each rank writes OUT/rank<r>.json: per row the optimizer steps
it took, its validation loss and the hyper-parameters its point sets, and the world size.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from tests.rehearsal.runs import GPU, ROOT, rehearse, sweep_points  # noqa: E402


def main(workspaces: str, out: str, rows: list[str]) -> None:
    strategy = yaml.safe_load((ROOT / GPU).read_text())["trainer"]["strategy"]
    points = sweep_points()
    record, world, rank = {}, None, 0
    for row in rows:
        run = points[row]
        os.chdir(Path(workspaces) / f"ws_{run.subset}")
        cli = rehearse(run, extra=("--trainer.devices=2", f"--trainer.strategy={strategy}"))
        hparams = {k: str(v) for k, v in cli.model.hparams.items() if isinstance(v, (str, int, float))}
        val = float(cli.trainer.callback_metrics["val/loss"])
        record[row] = {"steps": cli.trainer.global_step, "val_loss": val, "hparams": hparams}
        world, rank = cli.trainer.world_size, cli.trainer.global_rank
    Path(out).mkdir(parents=True, exist_ok=True)
    (Path(out) / f"rank{rank}.json").write_text(json.dumps({"rows": record, "world_size": world}))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3:])
