"""RSS of a training run over time, trainer and loader workers apart: does a long run hold its memory?

    python benchmarks/memory_long_run.py --minutes 60 --out runs/memory -- \
        fit --config configs/pretrain/base.yaml --config configs/pretrain/carla_tiny.yaml \
            --config configs/experiment/carla_tiny_x4.yaml

Runs `python cli.py <args>` as a child, samples the resident set size of the trainer process and of its child
processes (the DataLoader workers; the W&B service and other programs apart) every `--every` seconds into
`<out>/rss.csv`, draws `<out>/rss.png`, and prints the growth of each one's peak from the 5 minutes after
`--from_minute` to the last 5 minutes (or the 5 before `--to_minute`). Stops the run after `--minutes`; `--report`
reports an earlier run's CSV.
"""

from __future__ import annotations

import argparse
import csv
import subprocess
import sys
import time
from pathlib import Path

import psutil

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--every", type=float, default=15.0)
    ap.add_argument("--from_minute", type=float, default=10.0)
    ap.add_argument("--to_minute", type=float, default=None, help="compare with the 5 minutes before this minute")
    ap.add_argument("--out", default="runs/memory")
    ap.add_argument("--report", action="store_true", help="only report an earlier run's <out>/rss.csv")
    ap.add_argument("cli_args", nargs=argparse.REMAINDER)
    a = ap.parse_args(argv)
    if a.report:
        with open(Path(a.out) / "rss.csv") as f:
            rows = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]
        report(rows, a.from_minute, Path(a.out), to_minute=a.to_minute)
        return
    args = a.cli_args[1:] if a.cli_args[:1] == ["--"] else a.cli_args
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    proc = subprocess.Popen([sys.executable, str(ROOT / "cli.py"), *args], cwd=ROOT, stdout=open(out / "log.txt", "w"),
                            stderr=subprocess.STDOUT)  # fmt: skip
    rows: list[dict] = []
    t0 = time.time()
    try:
        while proc.poll() is None and time.time() - t0 < a.minutes * 60:
            try:
                p = psutil.Process(proc.pid)
                kids = p.children(recursive=True)
                trainer = p.memory_info().rss
            except psutil.Error:
                break
            rss = {"workers": 0, "other": 0}
            for k in kids:  # loader workers are this Python; the W&B service and others are not
                try:
                    kind = "workers" if "wandb" not in " ".join(k.cmdline()) and k.exe() == p.exe() else "other"
                    rss[kind] += k.memory_info().rss
                except psutil.Error:  # a worker that ended (validation loaders end every validation)
                    continue
            rows.append({"minute": round((time.time() - t0) / 60, 3), "trainer_mb": trainer / 2**20,
                         "workers_mb": rss["workers"] / 2**20, "other_mb": rss["other"] / 2**20})  # fmt: skip
            with open(out / "rss.csv", "w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=list(rows[0]))
                w.writeheader()
                w.writerows(rows)
            time.sleep(a.every)
    finally:
        if proc.poll() is None:  # Lightning turns SIGTERM into a graceful stop, which may take a while
            proc.terminate()
            try:
                proc.wait(60)
            except subprocess.TimeoutExpired:
                proc.kill()
    report(rows, a.from_minute, out)


def report(
    rows: list[dict], from_minute: float, out: Path, window: float = 5.0, to_minute: float | None = None
) -> None:
    """Print each process group's peak RSS over the `window` minutes from `from_minute` and over the `window` minutes
    before `to_minute` (default: the last ones; peaks: the resident set oscillates within a few steps, and the peak is
    what the host's limit meets)."""
    if not rows:
        print("no samples")
        return
    end = rows[-1]["minute"] if to_minute is None else min(to_minute, rows[-1]["minute"])
    rows_to = [r for r in rows if r["minute"] <= end]
    first = [r for r in rows if from_minute <= r["minute"] < from_minute + window]
    last = [r for r in rows_to if r["minute"] > end - window]
    if not first or first[0]["minute"] >= last[0]["minute"]:
        print(f"run too short for minute {from_minute} against the last {window} minutes")
        first = rows[: max(1, len(rows) // 2)]
    for key in ("trainer_mb", "workers_mb", "other_mb"):
        a, b = max(r[key] for r in first), max(r[key] for r in last)
        g = 100 * (b - a) / a if a else float("nan")
        print(f"{key:>11}: peak {a:7.0f} MB in minutes {first[0]['minute']:.1f}-{first[-1]['minute']:.1f} -> "
              f"{b:7.0f} MB in minutes {last[0]['minute']:.1f}-{last[-1]['minute']:.1f}  ({g:+.1f} %)")  # fmt: skip
    import numpy as np

    from topogpt.tools.curves import plot_curves

    m = np.array([r["minute"] for r in rows])
    keys = ("trainer", "workers", "other")
    curves = {f"{k} RSS (MB) / minute": np.stack([m, [r[f"{k}_mb"] for r in rows]], 1) for k in keys}
    plot_curves(curves, out / "rss.png", cols=2)
    print(f"curves: {out / 'rss.png'}")


if __name__ == "__main__":
    main()
