"""The OpenLane-V2 format, in one place: frame tokens, the ground truth, the devkit's pickles, the submission.

    gt = read_ground_truth("data/OpenLane-V2/val")                  # {(split, segment, timestamp): Frame}
    write_submission("runs/submission.pkl", submission(graphs))     # predicted LaneGraphs -> the devkit format
    method, pred = read_predictions("runs/submission.pkl")

Ground truth, the OpenLane-V2 layout, either
  - a data root holding per-frame files `<root>/<split>/<segment_id>/info/<timestamp>.json` (or one `<split>`
    folder of it), each with `annotation.lane_centerline` = [{id, points (N, 3), is_intersection_or_connector},
    ...] and `annotation.topology_lclc` (G, G); or
  - the devkit's collected pickle (`data_dict_subset_A_val.pkl` style): a dict keyed by (split, segment_id,
    timestamp) whose values hold `annotation` as above (and `sensor`, `pose`, read by the DataModule).

Submissions, the devkit's format (`openlanev2.centerline.evaluation`), as pickle or JSON:
    {'method': str, 'e2e': True, 'results': {token: {'predictions': {
        'lane_centerline': [{'id': int, 'points': (n, 3) float32, 'confidence': float in [0, 1]}, ...],
        'traffic_element': [], 'topology_lclc': (P, P) edge confidences, 'topology_lcte': (P, 0)}}}}
with tokens (split, segment_id, timestamp) in a pickle, "split/segment_id/timestamp" (or str() of the tuple)
strings in JSON. `submission` resamples every lane to 11 points (the devkit's) uniformly in arc length with its z
(a graph without z gets `z`); a lane's confidence is its score (1 where the graph has none); `topology_lclc[i, j]`
is 1 for each predicted edge i -> j and 0 elsewhere, so every edge counts at the devkit's 0.5 cut. Read back,
lanes keep their points when all lanes of a frame have the same count (as the devkit); otherwise every lane of
that frame is resampled to 11 points in 2-D arc length.

Pickles (GT and submissions) are read with a restricted unpickler (`SafeUnpickler`): a devkit pickle holds dicts,
lists, tuples, strings, numbers and numpy arrays / scalars, and any other global it names (a `__reduce__` that
would call `os.system`, say) is refused with the file and the global named, before anything in the file runs.
Every malformed input is an `OpenLaneV2Error` naming the file and the field.
"""

from __future__ import annotations

import _compat_pickle
import ast
import json
import pickle
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from topogpt.data.scene.geometry import resample_lanes
from topogpt.data.scene.lane_graph import LaneGraph

NUM_POINTS = 11
"""Points per lane of the devkit's validation GT and submissions."""

Token = tuple[str, str, str]


class OpenLaneV2Error(ValueError):
    """A malformed OpenLane-V2 input (GT, frame, submission); the message names the file and the field."""


@dataclass
class Frame:
    """One frame's lanes: points (M, K, 3) float64, topology (M, M), confidences (M,) or None."""

    points: np.ndarray
    topology: np.ndarray
    conf: np.ndarray | None = None


# ------------------------------------------------------------------------------------ pickles and files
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
        raise OpenLaneV2Error(
            f"{self.path}: refused to unpickle global {'.'.join(py3)}: a devkit pickle holds only dicts, lists, "
            "tuples, strings, numbers and numpy arrays (unpickling other objects can run code; write the file "
            "with those types, or as JSON)"
        )


def load_pickle(path: str | Path) -> Any:
    """The object of a pickle file, read with `SafeUnpickler` (dicts, lists, numbers, strings, numpy only).

    Raises:
        OpenLaneV2Error: naming the file and the refused global, or why the file is not a readable pickle.
    """
    path = Path(path)
    try:
        with path.open("rb") as f:
            return SafeUnpickler(f, path).load()
    except OpenLaneV2Error:
        raise
    except Exception as e:  # noqa: BLE001 - any unpickling failure is a malformed input
        raise OpenLaneV2Error(f"{path}: not a readable pickle ({type(e).__name__}: {e})") from e


def read_file(path: str | Path) -> Any:
    """A JSON file (`.json`) or a devkit pickle (anything else, through `load_pickle`)."""
    path = Path(path)
    if not path.exists():
        raise OpenLaneV2Error(f"{path}: no such file or directory")
    if path.suffix == ".json":
        try:
            return json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise OpenLaneV2Error(f"{path}: not valid JSON ({e})") from e
    return load_pickle(path)


# ------------------------------------------------------------------------------------ frame tokens
def frame_token(key: Any, where: str = "frame") -> Token:
    """(split, segment_id, timestamp) of a frame key: a tuple / list of three, a "split/segment_id/timestamp" name
    (`LaneGraph.name` of an OpenLane-V2 frame) or str() of the tuple.

    Raises:
        OpenLaneV2Error: naming `where` and the key.
    """
    if isinstance(key, str) and key.startswith("("):  # str() of a tuple token
        try:
            key = ast.literal_eval(key)
        except (ValueError, SyntaxError):
            pass
    if isinstance(key, str):
        parts = key.split("/")
        if len(parts) == 3 and all(parts):
            return tuple(parts)  # type: ignore[return-value]
    elif isinstance(key, (tuple, list)) and len(key) == 3:
        return tuple(str(k) for k in key)  # type: ignore[return-value]
    raise OpenLaneV2Error(
        f"{where}: frame key {key!r} is not (split, segment_id, timestamp) nor 'split/segment_id/timestamp' "
        "(OpenLane-V2 frames are named so; predict on an OpenLaneV2DataModule, e.g. over an export of rendered "
        "frames)"
    )


# ------------------------------------------------------------------------------------ lanes and topology
def _lane_points(lanes: Any, where: str, dims: tuple[int, ...] = (3,)) -> list[np.ndarray]:
    """(N, C) float64 points of every lane of a `lane_centerline` list; C in `dims`, N >= 2, finite."""
    if not isinstance(lanes, (list, tuple)):
        raise OpenLaneV2Error(f"{where}: expected a list of lanes, got {type(lanes).__name__}")
    out = []
    for i, lane in enumerate(lanes):
        field = f"{where}[{i}].points"
        if not isinstance(lane, dict) or "points" not in lane:
            raise OpenLaneV2Error(f"{field}: missing")
        try:
            p = np.asarray(lane["points"], dtype=np.float64)
        except (TypeError, ValueError, OverflowError) as e:
            raise OpenLaneV2Error(f"{field}: not a numeric array ({e})") from e
        if p.ndim != 2 or p.shape[1] not in dims or len(p) < 2:
            want = " or ".join(f"(N>=2, {c})" for c in dims)
            raise OpenLaneV2Error(f"{field}: expected shape {want}, got {p.shape}")
        if not np.isfinite(p).all():
            raise OpenLaneV2Error(f"{field}: contains NaN/inf")
        out.append(p)
    return out


def parse_annotation(annotation: Any, where: str, strict: bool = True) -> tuple[list[np.ndarray], np.ndarray]:
    """A frame's GT `annotation`: ([(N, 3) float32 points of each lane], (M, M) float64 `topology_lclc`).

    `strict` (the evaluator's): `lane_centerline` and `topology_lclc` must be there and points be (N, 3).
    Otherwise (the DataModule's): no lane list is no lanes, no topology no edges, and (N, 2) points get z = 0.
    Points are float32, as the devkit's `collect()` stores them.

    Raises:
        OpenLaneV2Error: naming `where` and the field.
    """
    if not isinstance(annotation, dict):
        raise OpenLaneV2Error(f"{where}: annotation: missing or not a dict")
    if strict and "lane_centerline" not in annotation:
        raise OpenLaneV2Error(f"{where}: annotation.lane_centerline: missing")
    lanes = annotation.get("lane_centerline") or []
    pts = _lane_points(lanes, f"{where}: annotation.lane_centerline", (3,) if strict else (2, 3))
    pts = [(p if p.shape[1] == 3 else np.concatenate([p, np.zeros((len(p), 1))], 1)).astype(np.float32) for p in pts]
    topo = annotation.get("topology_lclc")
    if topo is None and not strict:
        topo = np.zeros((len(pts), len(pts)))
    return pts, _topology(topo, len(pts), f"{where}: annotation.topology_lclc")


def _stack(points: list[np.ndarray]) -> np.ndarray:
    """(M, K, 3): as submitted when all lanes share K, else resampled to 11 points."""
    if not points:
        return np.zeros((0, NUM_POINTS, 3))
    if len({len(p) for p in points}) == 1:
        return np.stack(points)
    out = []
    for p in points:
        if np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1).sum() > 0:
            out.append(resample_lanes(p[None], NUM_POINTS, arc="norm_per_line")[0])
        else:  # a degenerate lane stays a point
            out.append(np.repeat(p[:1], NUM_POINTS, axis=0))
    return np.stack(out)


def _topology(value: Any, m: int, where: str) -> np.ndarray:
    if value is None:
        raise OpenLaneV2Error(f"{where}: missing")
    try:
        t = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise OpenLaneV2Error(f"{where}: not a numeric array ({e})") from e
    if m == 0 and t.size == 0:
        return np.zeros((0, 0))
    if t.shape != (m, m):
        raise OpenLaneV2Error(f"{where}: shape {t.shape}, expected shape ({m}, {m}) for {m} lanes")
    if not np.isfinite(t).all():
        raise OpenLaneV2Error(f"{where}: contains NaN/inf")
    return t


def _gt_frame(annotation: Any, where: str) -> Frame:
    pts, topo = parse_annotation(annotation, where)
    return Frame(_stack([p.astype(np.float64) for p in pts]), topo)


# ------------------------------------------------------------------------------------ ground truth
def read_ground_truth(path: str | Path) -> dict[Token, Frame]:
    """GT frames from an OpenLane-V2 data root (per-frame info JSON) or a collected pickle."""
    path = Path(path)
    frames: dict[Token, Frame] = {}
    if path.is_dir():
        files = sorted(path.glob("*/*/info/*.json")) or sorted(path.glob("*/info/*.json"))  # root or one split
        if not files:
            raise OpenLaneV2Error(f"{path}: no <split>/<segment_id>/info/<timestamp>.json files under it")
        for f in tqdm(files, desc="reading ground truth", disable=len(files) < 50):
            split, segment = f.parent.parent.parent.name, f.parent.parent.name
            data = read_file(f)
            if not isinstance(data, dict):
                raise OpenLaneV2Error(f"{f}: expected a JSON object")
            frames[(split, segment, f.stem)] = _gt_frame(data.get("annotation"), str(f))
        return frames
    data = read_file(path)
    if not isinstance(data, dict):
        raise OpenLaneV2Error(f"{path}: expected a dict keyed by (split, segment_id, timestamp)")
    for key, value in data.items():
        token = frame_token(key, str(path))
        where = f"{path}: [{key!r}]"
        if not isinstance(value, dict):
            raise OpenLaneV2Error(f"{where}: expected a dict with 'annotation'")
        frames[token] = _gt_frame(value.get("annotation"), where)
    return frames


# ------------------------------------------------------------------------------------ submissions
def read_predictions(path: str | Path, score_free: bool = False) -> tuple[str, dict[Token, Frame]]:
    """(method name, predicted frames) from a devkit submission (pickle or JSON)."""
    path = Path(path)
    data = read_file(path)
    if not isinstance(data, dict) or not isinstance(data.get("results"), dict):
        raise OpenLaneV2Error(f"{path}: field 'results' missing or not a dict (devkit submission format)")
    method = str(data.get("method", path.stem))
    frames: dict[Token, Frame] = {}
    for key, value in data["results"].items():
        token = frame_token(key, f"{path}: results")
        where = f"{path}: results[{key!r}].predictions"
        pred = value.get("predictions") if isinstance(value, dict) else None
        if not isinstance(pred, dict):
            raise OpenLaneV2Error(f"{where}: missing or not a dict")
        if "lane_centerline" not in pred:
            raise OpenLaneV2Error(f"{where}.lane_centerline: missing")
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
                    raise OpenLaneV2Error(f"{field}: missing or not a number ({c!r})") from None
                if not 0.0 <= conf[i] <= 1.0:  # NaN fails too
                    raise OpenLaneV2Error(
                        f"{field}: {c!r}, not a confidence in [0, 1] (the devkit's PR curve and the best-F1 cut-off "
                        "run over [0, 1]; squash scores into it, e.g. with a sigmoid)"
                    )
        topo = _topology(pred.get("topology_lclc"), len(pts), f"{where}.topology_lclc")
        frames[token] = Frame(_stack(pts), topo, conf)
    return method, frames


# ------------------------------------------------------------------------------------ scoring


def frame_predictions(graph: LaneGraph, num_points: int = 11, z: float = 0.0) -> dict[str, Any]:
    """One frame's `predictions` dict (module docstring)."""
    m = graph.num_lanes
    g = graph.resample(num_points) if m else graph
    zz = g.z if g.z is not None else np.full(g.lanes.shape[:2], z, np.float32)
    pts = np.concatenate([g.lanes, zz[..., None]], axis=-1).astype(np.float32)  # (M, K, 3)
    conf = np.ones(m, np.float32) if g.scores is None else np.asarray(g.scores, np.float32)
    topo = np.zeros((m, m), np.float32)
    if len(g.edges):
        topo[g.edges[:, 0], g.edges[:, 1]] = 1.0
    lanes = [{"id": i, "points": pts[i], "confidence": float(conf[i])} for i in range(m)]
    return {
        "lane_centerline": lanes,
        "traffic_element": [],
        "topology_lclc": topo,
        "topology_lcte": np.zeros((m, 0), np.float32),
    }


def submission(graphs: Iterable[LaneGraph], method: str = "topogpt", num_points: int = 11, z: float = 0.0) -> dict:
    """Predicted frames (named by their tokens) -> the submission dict; a frame predicted twice is refused."""
    results: dict[tuple[str, str, str], dict] = {}
    for g in graphs:
        token = frame_token(g.name, "submission")
        if token in results:
            raise OpenLaneV2Error(f"submission: frame {'/'.join(token)} predicted twice")
        results[token] = {"predictions": frame_predictions(g, num_points, z)}
    return {"method": method, "e2e": True, "results": results}


def write_submission(path: str | Path, sub: dict) -> Path:
    """Pickle a submission (the devkit reads pickles); parent folders are made."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        pickle.dump(sub, f, protocol=pickle.HIGHEST_PROTOCOL)
    return path
