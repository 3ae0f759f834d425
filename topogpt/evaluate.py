"""Score any method on OpenLane-V2 with the paper's Table 1 metrics.

    python -m topogpt.evaluate --gt <OpenLane-V2 annotations> --pred <results> [--json out.json]

Ground truth (`--gt`), the OpenLane-V2 layout, either
  - a data root holding per-frame files `<root>/<split>/<segment_id>/info/<timestamp>.json` (or one
    `<split>` folder of it), each with
    `annotation.lane_centerline` = [{id, points (N, 3), is_intersection_or_connector}, ...] and
    `annotation.topology_lclc` (G, G); or
  - the devkit's collected pickle (`data_dict_subset_A_val.pkl` style): a dict keyed by
    (split, segment_id, timestamp) whose values hold `annotation` as above.

Predictions (`--pred`), the devkit's submission format, as pickle or JSON:
    {'method': str, 'results': {token: {'predictions': {
        'lane_centerline': [{'id', 'points' (n, 3), 'confidence'}, ...],
        'topology_lclc': (P, P) edge confidences}}}}
with tokens (split, segment_id, timestamp) in a pickle, "split/segment_id/timestamp" (or str() of
the tuple) strings in JSON.

Scoring (docs/metrics.md): lane level (M-P, M-R, M-T) in scored mode, i.e. at the best-F1
confidence cut-off of the PR curve over all frames (pass `--score-free` to ignore confidences);
point level (G-IoU, SDA, G-F1, T-F1, JT-F1, APLS) on the predicted lanes kept at that cut-off, edges
where topology > 0.5. The table prints x100, like the paper's Table 1.

Lanes keep their submitted points when all lanes of a frame have the same count (as the devkit);
otherwise every lane of that frame is resampled to 11 points in 2-D arc length.

Pickles are read with a restricted unpickler (`SafeUnpickler`): a devkit pickle holds dicts, lists, tuples,
strings, numbers and numpy arrays / scalars, and any other global it names (a `__reduce__` that would call
`os.system`, say) is refused with the file and the global named, before anything in the file runs.
"""

from __future__ import annotations

import _compat_pickle
import argparse
import ast
import json
import math
import pickle
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from topogpt.data.scene.lane_graph import MIN_LANE_LENGTH, LaneGraph
from topogpt.metrics.functional.lane_level import (
    THRESHOLDS,
    lane_frame_record,
    lane_level_compute,
    resample_lanes_xy,
)
from topogpt.metrics.functional.point_level import (
    POINT_METRICS,
    PRESETS,
    point_level_compute,
    point_level_frame,
    resolve_config,
)

LANE_METRICS = ("M-P", "M-R", "M-T")
NUM_POINTS = 11
EDGE_THRESHOLD = 0.5  # devkit THRESHOLD_RELATIONSHIP_CONFIDENCE

Token = tuple[str, str, str]


class EvaluationInputError(ValueError):
    """Malformed ground truth or predictions; the message names the file and the field."""


@dataclass
class Frame:
    """One frame's lanes: points (M, K, 3) float64, topology (M, M), confidences (M,) or None."""

    points: np.ndarray
    topology: np.ndarray
    conf: np.ndarray | None = None


# ------------------------------------------------------------------------------------ reading
SAFE_PICKLE_GLOBALS = frozenset(
    {
        # containers and values (the pickle opcodes build list / dict / tuple / str / int / float themselves)
        *(("builtins", n) for n in ("set", "frozenset", "bytearray", "bytes", "complex", "slice", "range")),
        *(("builtins", n) for n in ("list", "dict", "tuple", "str", "int", "float", "bool")),
        ("collections", "OrderedDict"),
        ("collections", "defaultdict"),
        ("_codecs", "encode"),  # bytes in protocol 0-2 pickles: _codecs.encode(text, "latin1")
        # numpy arrays, dtypes and scalars (numpy 1.x: numpy.core, 2.x: numpy._core)
        *((f"numpy.{core}.multiarray", n) for core in ("core", "_core") for n in ("_reconstruct", "scalar")),
        *((f"numpy.{core}.numeric", "_frombuffer") for core in ("core", "_core")),  # protocol 5 arrays
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
    }
)
"""(module, name) of every global a devkit pickle (GT `data_dict_*.pkl`, submissions) may name."""


class SafeUnpickler(pickle.Unpickler):
    """`pickle.Unpickler` that resolves only `SAFE_PICKLE_GLOBALS`; the file is named in the refusal."""

    def __init__(self, file: Any, path: Path) -> None:
        super().__init__(file)
        self.path = path

    def find_class(self, module: str, name: str) -> Any:  # noqa: D102
        # Protocol 0-2 pickles name Python 2 modules (`__builtin__.set`); super() maps them as the check does.
        py3 = _compat_pickle.NAME_MAPPING.get((module, name))
        py3 = py3 or (_compat_pickle.IMPORT_MAPPING.get(module, module), name)
        if py3 in SAFE_PICKLE_GLOBALS:
            return super().find_class(module, name)
        raise EvaluationInputError(
            f"{self.path}: refused to unpickle global {'.'.join(py3)}: a devkit pickle holds only dicts, lists, "
            "tuples, strings, numbers and numpy arrays (unpickling other objects can run code; write the file "
            "with those types, or as JSON)"
        )


def load_pickle(path: str | Path) -> Any:
    """The object of a pickle file, read with `SafeUnpickler` (dicts, lists, numbers, strings, numpy only).

    Raises:
        EvaluationInputError: naming the file and the refused global, or why the file is not a readable pickle.
    """
    path = Path(path)
    try:
        with path.open("rb") as f:
            return SafeUnpickler(f, path).load()
    except EvaluationInputError:
        raise
    except Exception as e:  # noqa: BLE001 - any unpickling failure is a malformed input
        raise EvaluationInputError(f"{path}: not a readable pickle ({type(e).__name__}: {e})") from e


def _load(path: Path) -> Any:
    if not path.exists():
        raise EvaluationInputError(f"{path}: no such file or directory")
    if path.suffix == ".json":
        try:
            return json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise EvaluationInputError(f"{path}: not valid JSON ({e})") from e
    return load_pickle(path)


def _token(key: Any, where: str) -> Token:
    """(split, segment_id, timestamp) from a tuple / list or a "split/segment_id/timestamp" string."""
    if isinstance(key, str) and key.startswith("("):  # str() of a tuple token
        try:
            key = ast.literal_eval(key)
        except (ValueError, SyntaxError):
            pass
    if isinstance(key, str):
        parts = key.split("/")
        if len(parts) == 3:
            return tuple(parts)  # type: ignore[return-value]
    elif isinstance(key, (tuple, list)) and len(key) == 3:
        return tuple(str(k) for k in key)  # type: ignore[return-value]
    raise EvaluationInputError(f"{where}: frame key {key!r} is not (split, segment_id, timestamp)")


def _lane_points(lanes: Any, where: str) -> list[np.ndarray]:
    if not isinstance(lanes, (list, tuple)):
        raise EvaluationInputError(f"{where}: expected a list of lanes, got {type(lanes).__name__}")
    out = []
    for i, lane in enumerate(lanes):
        field = f"{where}[{i}].points"
        if not isinstance(lane, dict) or "points" not in lane:
            raise EvaluationInputError(f"{field}: missing")
        try:
            p = np.asarray(lane["points"], dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise EvaluationInputError(f"{field}: not a numeric array ({e})") from e
        if p.ndim != 2 or p.shape[1] != 3 or len(p) < 2:
            raise EvaluationInputError(f"{field}: expected shape (N>=2, 3), got {p.shape}")
        if not np.isfinite(p).all():
            raise EvaluationInputError(f"{field}: contains NaN/inf")
        out.append(p)
    return out


def _stack(points: list[np.ndarray]) -> np.ndarray:
    """(M, K, 3): as submitted when all lanes share K, else resampled to 11 points."""
    if not points:
        return np.zeros((0, NUM_POINTS, 3))
    if len({len(p) for p in points}) == 1:
        return np.stack(points)
    out = []
    for p in points:
        if np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1).sum() > 0:
            out.append(resample_lanes_xy(p[None], NUM_POINTS)[0])
        else:  # a degenerate lane stays a point
            out.append(np.repeat(p[:1], NUM_POINTS, axis=0))
    return np.stack(out)


def _topology(value: Any, m: int, where: str) -> np.ndarray:
    if value is None:
        raise EvaluationInputError(f"{where}: missing")
    try:
        t = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise EvaluationInputError(f"{where}: not a numeric array ({e})") from e
    if m == 0 and t.size == 0:
        return np.zeros((0, 0))
    if t.shape != (m, m):
        raise EvaluationInputError(f"{where}: expected shape ({m}, {m}) for {m} lanes, got {t.shape}")
    if not np.isfinite(t).all():
        raise EvaluationInputError(f"{where}: contains NaN/inf")
    return t


def _gt_frame(annotation: Any, where: str) -> Frame:
    if not isinstance(annotation, dict):
        raise EvaluationInputError(f"{where}.annotation: missing or not a dict")
    if "lane_centerline" not in annotation:
        raise EvaluationInputError(f"{where}.annotation.lane_centerline: missing")
    pts = _lane_points(annotation["lane_centerline"], f"{where}.annotation.lane_centerline")
    pts = [p.astype(np.float32).astype(np.float64) for p in pts]  # float32, as the devkit's collect() stores them
    topo = _topology(annotation.get("topology_lclc"), len(pts), f"{where}.annotation.topology_lclc")
    return Frame(_stack(pts), topo)


def read_ground_truth(path: str | Path) -> dict[Token, Frame]:
    """GT frames from an OpenLane-V2 data root (per-frame info JSON) or a collected pickle."""
    path = Path(path)
    frames: dict[Token, Frame] = {}
    if path.is_dir():
        files = sorted(path.glob("*/*/info/*.json")) or sorted(path.glob("*/info/*.json"))  # root or one split
        if not files:
            raise EvaluationInputError(f"{path}: no <split>/<segment_id>/info/<timestamp>.json files under it")
        for f in tqdm(files, desc="reading ground truth", disable=len(files) < 50):
            split, segment = f.parent.parent.parent.name, f.parent.parent.name
            data = _load(f)
            if not isinstance(data, dict):
                raise EvaluationInputError(f"{f}: expected a JSON object")
            frames[(split, segment, f.stem)] = _gt_frame(data.get("annotation"), str(f))
        return frames
    data = _load(path)
    if not isinstance(data, dict):
        raise EvaluationInputError(f"{path}: expected a dict keyed by (split, segment_id, timestamp)")
    for key, value in data.items():
        token = _token(key, str(path))
        where = f"{path}: [{key!r}]"
        if not isinstance(value, dict):
            raise EvaluationInputError(f"{where}: expected a dict with 'annotation'")
        frames[token] = _gt_frame(value.get("annotation"), where)
    return frames


def read_predictions(path: str | Path, score_free: bool = False) -> tuple[str, dict[Token, Frame]]:
    """(method name, predicted frames) from a devkit submission (pickle or JSON)."""
    path = Path(path)
    data = _load(path)
    if not isinstance(data, dict) or not isinstance(data.get("results"), dict):
        raise EvaluationInputError(f"{path}: field 'results' missing or not a dict (devkit submission format)")
    method = str(data.get("method", path.stem))
    frames: dict[Token, Frame] = {}
    for key, value in data["results"].items():
        token = _token(key, f"{path}: results")
        where = f"{path}: results[{key!r}].predictions"
        pred = value.get("predictions") if isinstance(value, dict) else None
        if not isinstance(pred, dict):
            raise EvaluationInputError(f"{where}: missing or not a dict")
        if "lane_centerline" not in pred:
            raise EvaluationInputError(f"{where}.lane_centerline: missing")
        lanes = pred["lane_centerline"]
        pts = _lane_points(lanes, f"{where}.lane_centerline")
        conf = None
        if not score_free:
            conf = np.zeros(len(pts))
            for i, lane in enumerate(lanes):
                c = lane.get("confidence")
                field = f"{where}.lane_centerline[{i}].confidence"
                try:
                    conf[i] = float(c)
                except (TypeError, ValueError):
                    raise EvaluationInputError(f"{field}: missing or not a number ({c!r})") from None
                if not math.isfinite(conf[i]):
                    raise EvaluationInputError(f"{field}: NaN/inf")
        topo = _topology(pred.get("topology_lclc"), len(pts), f"{where}.topology_lclc")
        frames[token] = Frame(_stack(pts), topo, conf)
    return method, frames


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
        EvaluationInputError: a GT frame without prediction, or a prediction for an unknown frame.
    """
    missing = sorted(set(gt) - set(pred))
    if missing:
        raise EvaluationInputError(
            f"{pred_name}: no prediction for {len(missing)} GT frame(s), e.g. results[{missing[0]!r}]"
        )
    extra = sorted(set(pred) - set(gt))
    if extra:
        raise EvaluationInputError(f"{pred_name}: {len(extra)} frame(s) not in {gt_name}, e.g. results[{extra[0]!r}]")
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
    except EvaluationInputError as e:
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
