"""Plausibility of sampled lane graphs: their statistics against real scenes, a distance per statistic, one PNG.

Used by `python -m topogpt.tools.prior sample` to score unconditional samples of a prior against the real scenes
of a held-out split. The statistics (`scene_statistics`):

- `lanes_per_scene` (per scene, lanes): M.
- `lane_length` (per lane, m): arc length of the polyline.
- `lane_curvature` (per lane, rad / m): mean absolute curvature, the sum of the absolute turning angles between
  consecutive segments over the arc length (lanes shorter than `MIN_LENGTH_M` are left out).
- `forks_per_scene` (per scene, forks): lanes with 2 or more successors (out-degree >= 2 in the graph's edges).
- `merges_per_scene` (per scene, merges): lanes with 2 or more predecessors (in-degree >= 2).
- `edges_per_scene` (per scene, edges): successor links.

Edges are the graph's own: for generated graphs the tokenizer's endpoint rule (successor where an end and a start
are within `endpoint_eps`, 0.5 m), for prepared scenes the source's, whose connected endpoints coincide (the rule
recovers them, docs/design.md "endpoint snapping").

Distance per statistic (our choice): the 1-D Wasserstein distance W1 between the empirical distributions
(`scipy.stats.wasserstein_distance`: the area between the two CDFs, in the statistic's unit; for counts, how many
lanes / forks a scene is off on average under the best matching), and W1 divided by the standard deviation of the
real distribution (`w1_over_std`, unit-free, comparable across statistics). The share of samples that parse into
valid graphs (`valid_share`) is reported next to them. `plot_histograms` draws, per statistic, the real and the
sampled histograms (densities over shared bins) in one PNG.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import cv2
import numpy as np
from scipy.stats import wasserstein_distance

from topogpt.data.scene.lane_graph import LaneGraph
from topogpt.tools.curves import write_panels

#: statistic -> (unit, integer-valued)
STATISTICS: dict[str, tuple[str, bool]] = {
    "lanes_per_scene": ("lanes", True),
    "lane_length": ("m", False),
    "lane_curvature": ("rad/m", False),
    "forks_per_scene": ("forks", True),
    "merges_per_scene": ("merges", True),
    "edges_per_scene": ("edges", True),
}
MIN_LENGTH_M = 0.5  # lanes shorter than this get no curvature (their turning angles are noise)


def lane_length(lanes: np.ndarray) -> np.ndarray:
    """(M, K, 2) polylines, metres -> (M,) arc lengths, metres."""
    if len(lanes) == 0:
        return np.zeros(0)
    return np.linalg.norm(np.diff(np.asarray(lanes, np.float64), axis=1), axis=-1).sum(axis=1)  # (M, K-1) -> (M,)


def lane_curvature(lanes: np.ndarray, min_length: float = MIN_LENGTH_M) -> np.ndarray:
    """(M, K, 2) polylines, metres -> (M,) mean absolute curvature, rad / m (NaN for lanes under `min_length`).

    The turning angle between consecutive segments is atan2(cross, dot), 0 at a zero-length segment.
    """
    lanes = np.asarray(lanes, np.float64)
    if len(lanes) == 0 or lanes.shape[1] < 3:
        return np.full(len(lanes), np.nan)
    seg = np.diff(lanes, axis=1)  # (M, K-1, 2)
    a, b = seg[:, :-1], seg[:, 1:]  # (M, K-2, 2) each
    cross = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    dot = (a * b).sum(-1)
    turn = np.abs(np.arctan2(cross, dot)).sum(axis=1)  # (M, K-2) -> (M,) radians
    length = lane_length(lanes)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(length >= min_length, turn / length, np.nan)


def scene_statistics(graphs: Sequence[LaneGraph]) -> dict[str, np.ndarray]:
    """Per statistic of `STATISTICS` (see the module docstring), the pooled values of the scenes, float64 arrays."""
    per_scene: dict[str, list[float]] = {
        k: [] for k in ("lanes_per_scene", "forks_per_scene", "merges_per_scene", "edges_per_scene")
    }
    length, curvature = [], []
    for g in graphs:
        m = g.num_lanes
        e = np.asarray(g.edges, np.int64).reshape(-1, 2)
        per_scene["lanes_per_scene"].append(m)
        per_scene["forks_per_scene"].append(int((np.bincount(e[:, 0], minlength=m) >= 2).sum()))
        per_scene["merges_per_scene"].append(int((np.bincount(e[:, 1], minlength=m) >= 2).sum()))
        per_scene["edges_per_scene"].append(len(e))
        length.append(lane_length(g.lanes))
        c = lane_curvature(g.lanes)
        curvature.append(c[np.isfinite(c)])
    out = {k: np.asarray(v, np.float64) for k, v in per_scene.items()}
    out["lane_length"] = np.concatenate(length) if length else np.zeros(0)
    out["lane_curvature"] = np.concatenate(curvature) if curvature else np.zeros(0)
    return {k: out[k] for k in STATISTICS}


def distances(sampled: Mapping[str, np.ndarray], real: Mapping[str, np.ndarray]) -> dict[str, dict[str, float]]:
    """Per statistic: means, counts, W1 and W1 / std(real) of `sampled` against `real` (`scene_statistics` outputs).

    A statistic with no values on either side gets NaN distances.
    """
    out = {}
    for k in STATISTICS:
        s, r = np.asarray(sampled[k], np.float64), np.asarray(real[k], np.float64)
        w1 = float(wasserstein_distance(s, r)) if len(s) and len(r) else float("nan")
        std = float(r.std()) if len(r) else float("nan")
        out[k] = {
            "real_mean": float(r.mean()) if len(r) else float("nan"),
            "sampled_mean": float(s.mean()) if len(s) else float("nan"),
            "n_real": int(len(r)),
            "n_sampled": int(len(s)),
            "w1": w1,
            "w1_over_std": w1 / std if std > 0 else float("nan"),
        }
    return out


def is_valid(graph: LaneGraph) -> bool:
    """Whether a generated graph decoded without dropping anything: no malformed lane group and no zero-length lane
    (`LaneTokenizer.decode_points`' `skips`), i.e. its token sequence decodes strictly into a LaneGraph."""
    return not any(graph.skips.get(k) for k in ("malformed_lanes", "degenerate_lanes"))


def plausibility(
    samples: Sequence[LaneGraph], real: Sequence[LaneGraph], reference: Sequence[LaneGraph] | None = None
) -> dict[str, object]:
    """Scores of `samples` against `real` scenes: {"valid_share", "num_samples", "num_real", "statistics": {stat:
    `distances` row}}; with `reference` (e.g. real scenes through the tokenizer, what a perfect prior would draw),
    each row also has `reference_w1` and `reference_w1_over_std`, the same distances for `reference`."""
    real_stats = scene_statistics(real)
    rows = distances(scene_statistics(samples), real_stats)
    if reference is not None:
        ref = distances(scene_statistics(reference), real_stats)
        for k in rows:
            rows[k]["reference_w1"] = ref[k]["w1"]
            rows[k]["reference_w1_over_std"] = ref[k]["w1_over_std"]
    return {
        "num_samples": len(samples),
        "num_real": len(real),
        "valid_share": sum(is_valid(g) for g in samples) / max(1, len(samples)),
        "statistics": rows,
    }


def format_table(scores: Mapping[str, object]) -> str:
    """Markdown table of `plausibility` scores (one row per statistic, then the valid share)."""
    rows: Mapping[str, Mapping[str, float]] = scores["statistics"]  # type: ignore[assignment]
    has_ref = any("reference_w1" in r for r in rows.values())
    head = "| statistic | unit | real mean | sampled mean | W1 | W1 / std(real) |"
    head += " reference W1 (W1 / std) |" if has_ref else ""
    lines = [head, "|" + "---|" * (7 if has_ref else 6)]
    for k, r in rows.items():
        line = (
            f"| {k} | {STATISTICS[k][0]} | {r['real_mean']:.3g} | {r['sampled_mean']:.3g} | {r['w1']:.3g} | "
            f"{r['w1_over_std']:.3f} |"
        )
        if has_ref:
            line += f" {r['reference_w1']:.3g} ({r['reference_w1_over_std']:.3f}) |"
        lines.append(line)
    lines.append(
        f"\nvalid graphs: {100 * float(scores['valid_share']):.1f} % of {scores['num_samples']} samples "  # type: ignore[arg-type]
        f"(real scenes: {scores['num_real']})"
    )
    return "\n".join(lines)


def _bins(real: np.ndarray, sampled: np.ndarray, integer: bool, n: int = 30) -> np.ndarray:
    """Shared bin edges from the smallest value to the 99.5 % quantile of both, at most 1.5 x the real one's
    (a far tail of either side lands in the last bin)."""
    both = np.concatenate([np.asarray(real, np.float64), np.asarray(sampled, np.float64)])
    if len(both) == 0:
        return np.linspace(0.0, 1.0, n + 1)
    lo, hi = float(both.min()), float(np.quantile(both, 0.995))
    if len(real):
        hi = min(hi, max(1.5 * float(np.quantile(real, 0.995)), float(np.max(real)) if integer else 0.0))
    if integer:
        step = max(1, int(np.ceil((hi - lo + 1) / n)))
        return np.arange(np.floor(lo) - 0.5, np.ceil(hi) + step + 0.5, step)
    return np.linspace(lo, hi if hi > lo else lo + 1.0, n + 1)


def _panel(name: str, real: np.ndarray, sampled: np.ndarray, row: Mapping[str, float], size: tuple[int, int]):
    """One histogram panel: real as grey bars, sampled as a red outline (densities over shared bins)."""
    unit, integer = STATISTICS[name]
    h, w = size
    img = np.full((h, w, 3), 255, np.uint8)
    left, right, top, bottom = 44, 10, 40, 30
    edges = _bins(real, sampled, integer)
    dens = [np.histogram(np.clip(v, edges[0], edges[-1]), edges)[0] / max(1, len(v)) for v in (real, sampled)]
    ymax = max(float(max(d.max() for d in dens)), 1e-9) * 1.08
    pw, ph = w - left - right, h - top - bottom
    xs = left + (edges - edges[0]) / (edges[-1] - edges[0]) * pw

    def y(v: float) -> int:
        return int(round(top + ph * (1.0 - v / ymax)))

    font = cv2.FONT_HERSHEY_SIMPLEX
    for i, v in enumerate(dens[0]):  # real: filled grey bars
        cv2.rectangle(img, (int(round(xs[i])), y(v)), (int(round(xs[i + 1])) - 1, top + ph), (170, 170, 170), -1)
    pts = []
    for i, v in enumerate(dens[1]):  # sampled: red step outline
        pts += [(int(round(xs[i])), y(v)), (int(round(xs[i + 1])), y(v))]
    if pts:
        cv2.polylines(img, [np.asarray([(pts[0][0], top + ph), *pts, (pts[-1][0], top + ph)], np.int32)], False,
                      (220, 40, 40), 2, cv2.LINE_AA)  # fmt: skip
    cv2.rectangle(img, (left, top), (w - right, top + ph), (120, 120, 120), 1)
    for t in np.linspace(0, 1, 5):
        v = edges[0] + t * (edges[-1] - edges[0])
        xx = int(round(left + t * pw))
        label = f"{int(round(v))}" if integer else f"{v:.3g}"
        if integer:  # at the centre of the bin holding the value
            xx = int(round(left + (round(v) - edges[0]) / (edges[-1] - edges[0]) * pw))
        cv2.putText(img, label, (min(xx - 10, w - 30), h - 14), font, 0.33, (60, 60, 60), 1, cv2.LINE_AA)
        yy = int(round(top + t * ph))
        cv2.putText(img, f"{ymax * (1 - t):.2f}", (2, yy + 4), font, 0.3, (60, 60, 60), 1, cv2.LINE_AA)
    cv2.putText(img, f"{name} ({unit})", (left, 14), font, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(
        img,
        f"W1 {row['w1']:.3g}  W1/std {row['w1_over_std']:.2f}  mean {row['real_mean']:.3g} / {row['sampled_mean']:.3g}",
        (left, 30), font, 0.33, (0, 0, 0), 1, cv2.LINE_AA,
    )  # fmt: skip
    cv2.putText(img, "share", (2, top - 4), font, 0.3, (60, 60, 60), 1, cv2.LINE_AA)
    cv2.putText(img, "last bin: and above", (w - right - 118, top + 12), font, 0.3, (60, 60, 60), 1, cv2.LINE_AA)
    return img


def plot_histograms(
    sampled: Mapping[str, np.ndarray],
    real: Mapping[str, np.ndarray],
    scores: Mapping[str, object],
    out: str | Path,
    panel: tuple[int, int] = (220, 360),
    cols: int = 3,
) -> Path:
    """One PNG: per statistic, the histogram of the real values (grey bars) and of the sampled ones (red outline),
    each as a share of its own count over shared bins, with W1 in the panel's title; a last panel with the legend
    and the valid share. Returns the path."""
    rows: Mapping[str, Mapping[str, float]] = scores["statistics"]  # type: ignore[assignment]
    panels = [_panel(k, np.asarray(real[k]), np.asarray(sampled[k]), rows[k], panel) for k in STATISTICS]
    legend = np.full((*panel, 3), 255, np.uint8)
    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.rectangle(legend, (20, 40), (44, 56), (170, 170, 170), -1)
    cv2.putText(legend, f"real scenes ({scores['num_real']})", (52, 54), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.line(legend, (20, 80), (44, 80), (220, 40, 40), 2, cv2.LINE_AA)
    cv2.putText(legend, f"samples ({scores['num_samples']})", (52, 86), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    valid = 100 * float(scores["valid_share"])  # type: ignore[arg-type]
    cv2.putText(legend, f"valid graphs: {valid:.1f} %", (20, 124), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    panels.append(legend)
    return write_panels(panels, out, cols, "plausibility")
