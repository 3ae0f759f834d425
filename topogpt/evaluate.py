"""Score any method on OpenLane-V2 with the paper's Table 1 metrics: the command line over
`topogpt.data.openlanev2.format` (the GT and submission files) and the metrics.

    python -m topogpt.evaluate --gt <OpenLane-V2 annotations> --pred <results> [--json out.json]

Ground truth (`--gt`): an OpenLane-V2 data root (`<split>/<segment_id>/info/<timestamp>.json`, or one `<split>`
folder of it) or the devkit's collected pickle. Predictions (`--pred`): the devkit's submission format, as pickle or
JSON. Both are read by the format module (its docstring has the layouts; pickles through a restricted unpickler).

Scoring (docs/metrics.md): lane level (M-P, M-R, M-T) in scored mode, i.e. at the best-F1
confidence cut-off of the PR curve over all frames (pass `--score-free` to ignore confidences);
point level (G-IoU, SDA, G-F1, T-F1, JT-F1, APLS) on the predicted lanes kept at that cut-off, edges
where topology > 0.5. The table prints x100, like the paper's Table 1.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from topogpt.data.openlanev2.format import (  # noqa: F401 - the readers and the error, also by their old names here
    Frame,
    OpenLaneV2Error,
    Token,
    load_pickle,
    read_ground_truth,
    read_predictions,
)
from topogpt.data.scene.lane_graph import MIN_LANE_LENGTH, LaneGraph
from topogpt.metrics.functional.lane_level import THRESHOLDS, lane_frame_record, lane_level_compute
from topogpt.metrics.functional.point_level import (
    POINT_METRICS,
    PRESETS,
    point_level_compute,
    point_level_frame,
    resolve_config,
)

LANE_METRICS = ("M-P", "M-R", "M-T")
EDGE_THRESHOLD = 0.5  # devkit THRESHOLD_RELATIONSHIP_CONFIDENCE

EvaluationInputError = OpenLaneV2Error
"""The error of a malformed GT or submission file (its old name; the format module's `OpenLaneV2Error`)."""


# ------------------------------------------------------------------------------------ scoring
def _graph(frame: Frame, keep: np.ndarray | None = None, name: str = "") -> tuple[LaneGraph, int]:
    """LaneGraph of the kept lanes (edges where topology > 0.5) and the number of zero-length lanes
    left out of it (LaneGraph refuses them; counted and reported, the lane level still sees them)."""
    pts, topo = frame.points, frame.topology
    keep = np.ones(len(pts), bool) if keep is None else keep.copy()
    length = np.linalg.norm(np.diff(pts[..., :2].astype(np.float32), axis=1), axis=-1).sum(axis=1)
    short = keep & (length < MIN_LANE_LENGTH)
    keep &= ~short
    pts, topo = pts[keep], topo[np.ix_(keep, keep)]
    edges = np.argwhere(topo > EDGE_THRESHOLD)
    edges = edges[edges[:, 0] != edges[:, 1]]
    return LaneGraph(pts[..., :2], edges, z=pts[..., 2], name=name), int(short.sum())


def evaluate(
    gt: dict[Token, Frame],
    pred: dict[Token, Frame],
    preset: str = "openlanev2",
    thresholds: Sequence[float] = THRESHOLDS,
    progress: bool = True,
    gt_name: str = "ground truth",
    pred_name: str = "predictions",
) -> dict[str, Any]:
    """Lane-level and point-level metrics of `pred` against `gt` (fractions; see the module doc).

    Raises:
        OpenLaneV2Error: a GT frame without prediction, or a prediction for an unknown frame.
    """
    missing = sorted(set(gt) - set(pred))
    if missing:
        raise OpenLaneV2Error(
            f"{pred_name}: no prediction for {len(missing)} GT frame(s), e.g. results[{missing[0]!r}]"
        )
    extra = sorted(set(pred) - set(gt))
    if extra:
        raise OpenLaneV2Error(f"{pred_name}: {len(extra)} frame(s) not in {gt_name}, e.g. results[{extra[0]!r}]")
    tokens = sorted(gt)
    scored = all(pred[t].conf is not None for t in tokens)
    records = [
        lane_frame_record(gt[t].points, gt[t].topology, pred[t].points, pred[t].topology, pred[t].conf, thresholds)
        for t in tqdm(tokens, desc="lane level", disable=not progress)
    ]
    lane = lane_level_compute(records, thresholds, scored=scored)
    cutoff = lane.get("cutoff", float("nan")) if scored else float("nan")
    cfg = resolve_config(preset)
    sums, counts = np.zeros(len(POINT_METRICS)), np.zeros(len(POINT_METRICS))
    dropped = 0
    for t in tqdm(tokens, desc="point level", disable=not progress):
        p = pred[t]
        keep = None if not scored or math.isnan(cutoff) else p.conf >= cutoff
        name = "/".join(t)
        pg, n_p = _graph(p, keep, f"{pred_name} {name}")
        tg, n_g = _graph(gt[t], None, f"{gt_name} {name}")
        dropped += n_p + n_g
        vals = point_level_frame(pg, tg, cfg)
        ok = ~np.isnan(vals)
        sums[ok] += vals[ok]
        counts[ok] += 1
    point = point_level_compute(sums, counts)
    out: dict[str, Any] = {"frames": len(tokens), "scored": scored, "cutoff": cutoff, "preset": preset}
    out["point_level_zero_length_lanes_dropped"] = dropped
    out.update({k: v for k, v in lane.items() if k != "PR-curve"})
    out.update(point)
    if scored:
        out["PR-curve"] = np.asarray(lane["PR-curve"]).tolist()
    return out


def format_table(method: str, results: dict[str, Any]) -> str:
    """The paper's Table 1 layout, values x100."""
    width = max(len(method), len("Method"))
    head1 = f"{'':<{width}} | {'lane-level metric':^20} | {'point-level metric':^41}"
    head2 = f"{'Method':<{width}} | " + " ".join(f"{c:>6}" for c in LANE_METRICS) + " | "
    head2 += " ".join(f"{c:>6}" for c in POINT_METRICS)

    def cell(name: str) -> str:
        v = results.get(name, float("nan"))
        return f"{'n/a':>6}" if v is None or math.isnan(v) else f"{100 * v:6.1f}"

    row = f"{method:<{width}} | " + " ".join(cell(c) for c in LANE_METRICS) + " | "
    row += " ".join(cell(c) for c in POINT_METRICS)
    rule = "-" * max(len(head2), len(row))
    cut = results.get("cutoff", float("nan"))
    note = f"{results['frames']} frames; " + (
        f"best-F1 confidence cut-off {cut:.4g} "
        f"(F1 {100 * results.get('F1', 0):.1f}, DET_l {100 * results.get('DET_l', 0):.1f})"
        if results.get("scored") and not math.isnan(cut)
        else "score-free (all predictions kept)"
    )
    return "\n".join([rule, head1, head2, rule, row, rule, note])


def _jsonable(results: dict[str, Any]) -> dict[str, Any]:
    def conv(v: Any) -> Any:
        if isinstance(v, float) and math.isnan(v):
            return None
        if isinstance(v, (np.floating, np.integer)):
            return conv(v.item())
        return v

    return {k: conv(v) for k, v in results.items()}


def main(argv: Iterable[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m topogpt.evaluate",
        description="Lane-level (M-P, M-R, M-T) and point-level (G-IoU, SDA, G-F1, T-F1, JT-F1, APLS) "
        "metrics of OpenLane-V2 submissions, printed like the paper's Table 1 (x100).",
    )
    ap.add_argument(
        "--gt", required=True, help="OpenLane-V2 data root (<split>/<segment>/info/*.json) or collected .pkl"
    )
    ap.add_argument("--pred", required=True, help="devkit submission (.pkl or .json)")
    ap.add_argument("--json", default=None, help="write the numbers (fractions) to this JSON file")
    ap.add_argument("--preset", default="openlanev2", choices=sorted(PRESETS), help="point-level parameter set")
    ap.add_argument("--score-free", action="store_true", help="ignore confidences: every prediction counts")
    ap.add_argument("--method", default=None, help="name in the table (default: the submission's 'method')")
    ap.add_argument(
        "--frames",
        default="all",
        choices=("all", "predicted"),
        help="all: every GT frame must be predicted (an official split); predicted: score the GT frames the "
        "submission predicts (a split of the run's own, e.g. split_mode geographic over a data root)",
    )
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(list(argv) if argv is not None else None)
    try:
        gt = read_ground_truth(args.gt)
        method, pred = read_predictions(args.pred, score_free=args.score_free)
        if args.frames == "predicted":
            kept = {t: f for t, f in gt.items() if t in pred}
            print(f"scoring the {len(kept)} of {len(gt)} GT frames the submission predicts (--frames predicted)")
            gt = kept
        results = evaluate(
            gt, pred, preset=args.preset, progress=not args.no_progress, gt_name=args.gt, pred_name=args.pred
        )
    except OpenLaneV2Error as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    method = args.method or method
    print(format_table(method, results))
    if results["point_level_zero_length_lanes_dropped"]:
        print(
            f"note: {results['point_level_zero_length_lanes_dropped']} zero-length lane(s) left out of the point level"
        )
    if args.json:
        Path(args.json).write_text(json.dumps({"method": method, **_jsonable(results)}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
