"""Plot training curves from a Lightning CSV log (`runs/csv/version_*/metrics.csv`) as one PNG.

    python -m topogpt.tools.curves runs/csv/version_0/metrics.csv --out runs/curves.png
    python -m topogpt.tools.curves runs/csv/version_0/metrics.csv --keys train/loss val/loss val/token_acc

One panel per metric against the global step, drawn with OpenCV (no plotting library needed), and a
short text summary (first / last / best value per metric) on stdout.
"""

from __future__ import annotations

import argparse
import csv
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

DEFAULT_KEYS = ("train/loss", "val/loss", "val/token_acc", "val/M-P", "val/M-R", "val/lane_f1")


def read_curves(path: str | Path, keys: Sequence[str] | None = None) -> dict[str, np.ndarray]:
    """{metric: (N, 2) float64 [step, value]} for the metrics in `keys` present in the log (all when None).

    Lightning's CSVLogger writes one row per logging call with empty cells for the other metrics;
    empty and non-finite cells are skipped.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"curves: no metrics log at {path}")
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        if reader.fieldnames is None or "step" not in reader.fieldnames:
            raise ValueError(f"curves: {path} has no 'step' column (not a Lightning CSV log?)")
        cols = [k for k in (keys or reader.fieldnames) if k in reader.fieldnames and k not in ("step", "epoch")]
        data: dict[str, list[tuple[float, float]]] = {k: [] for k in cols}
        for row in reader:
            try:
                step = float(row["step"])
            except (TypeError, ValueError):
                continue
            for k in cols:
                v = row.get(k)
                if v not in (None, ""):
                    fv = float(v)
                    if np.isfinite(fv):
                        data[k].append((step, fv))
    return {k: np.asarray(v, np.float64) for k, v in data.items() if v}


def _panel(name: str, xy: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    h, w = size
    img = np.full((h, w, 3), 255, np.uint8)
    left, right, top, bottom = 58, 12, 24, 30
    x, y = xy[:, 0], xy[:, 1]
    x0, x1 = float(x.min()), float(max(x.max(), x.min() + 1))
    y0, y1 = float(y.min()), float(y.max())
    if y1 - y0 < 1e-12:
        y0, y1 = y0 - 0.5, y1 + 0.5
    pad = 0.05 * (y1 - y0)
    y0, y1 = y0 - pad, y1 + pad
    px = left + (x - x0) / (x1 - x0) * (w - left - right)
    py = top + (y1 - y) / (y1 - y0) * (h - top - bottom)
    cv2.rectangle(img, (left, top), (w - right, h - bottom), (200, 200, 200), 1)
    font = cv2.FONT_HERSHEY_SIMPLEX
    for t in np.linspace(0, 1, 5):
        yy = int(round(top + t * (h - top - bottom)))
        cv2.line(img, (left, yy), (w - right, yy), (235, 235, 235), 1)
        cv2.putText(img, f"{y1 - t * (y1 - y0):.3g}", (4, yy + 4), font, 0.35, (80, 80, 80), 1, cv2.LINE_AA)
        xx = int(round(left + t * (w - left - right)))
        cv2.putText(img, f"{x0 + t * (x1 - x0):.0f}", (xx - 12, h - 12), font, 0.35, (80, 80, 80), 1, cv2.LINE_AA)
    pts = np.stack([px, py], 1).round().astype(np.int32)
    if len(pts) > 1:
        cv2.polylines(img, [pts], False, (200, 90, 30), 1, cv2.LINE_AA)
    for p in pts if len(pts) <= 60 else pts[-1:]:
        cv2.circle(img, (int(p[0]), int(p[1])), 2, (200, 90, 30), -1, cv2.LINE_AA)
    cv2.putText(img, f"{name}  (last {y[-1]:.4g})", (left, 16), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "step", (w - right - 30, h - 2), font, 0.35, (80, 80, 80), 1, cv2.LINE_AA)
    return img


def plot_curves(
    curves: dict[str, np.ndarray], out: str | Path, panel: tuple[int, int] = (240, 420), cols: int = 3
) -> Path:
    """Write one PNG with a panel per metric (row-major, `cols` per row); returns its path."""
    if not curves:
        raise ValueError("curves: nothing to plot (none of the requested metrics is in the log)")
    panels = [_panel(k, v, panel) for k, v in curves.items()]
    return write_panels(panels, out, min(cols, len(panels)), "curves")


def write_panels(panels: list[np.ndarray], out: str | Path, cols: int, who: str) -> Path:
    """Write equal-size RGB panels as one PNG, row-major with `cols` per row (blank panels fill the last row)."""
    panels = list(panels)
    while len(panels) % cols:
        panels.append(np.full_like(panels[0], 255))
    grid = np.concatenate([np.concatenate(panels[i : i + cols], 1) for i in range(0, len(panels), cols)], 0)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), grid[..., ::-1]):
        raise OSError(f"{who}: could not write {out}")
    return out


def summarize(curves: dict[str, np.ndarray]) -> str:
    """One line per metric: first, last, min and max with their steps."""
    lines = []
    for k, v in curves.items():
        lo, hi = int(np.argmin(v[:, 1])), int(np.argmax(v[:, 1]))
        lines.append(
            f"{k:>24}: first {v[0, 1]:.4g} @ {v[0, 0]:.0f}, last {v[-1, 1]:.4g} @ {v[-1, 0]:.0f}, "
            f"min {v[lo, 1]:.4g} @ {v[lo, 0]:.0f}, max {v[hi, 1]:.4g} @ {v[hi, 0]:.0f}  ({len(v)} points)"
        )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> Path:
    """Command-line entry point."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("log", help="a Lightning CSV log (metrics.csv)")
    p.add_argument("--keys", nargs="+", default=list(DEFAULT_KEYS), help="metrics to plot (those present)")
    p.add_argument("--out", default=None, help="PNG path (default: curves.png beside the log)")
    args = p.parse_args(argv)
    curves = read_curves(args.log, args.keys)
    out = plot_curves(curves, args.out or Path(args.log).with_name("curves.png"))
    print(summarize(curves))
    print(f"wrote {out}")
    return out


if __name__ == "__main__":
    main()
