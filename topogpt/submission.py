"""Predicted LaneGraphs -> an OpenLane-V2 submission (the devkit's format; `python -m topogpt.evaluate` reads it).

    sub = submission(graphs, method="topogpt")          # graphs named "split/segment_id/timestamp"
    write_submission("runs/submission.pkl", sub)

The format (`openlanev2.centerline.evaluation` and `topogpt.evaluate`):
    {'method': str, 'e2e': True, 'results': {(split, segment_id, timestamp): {'predictions': {
        'lane_centerline': [{'id': int, 'points': (11, 3) float32, 'confidence': float}, ...],
        'traffic_element': [], 'topology_lclc': (P, P) float32, 'topology_lcte': (P, 0) float32}}}}

Every lane is resampled to `num_points` (11, the devkit's) uniformly in arc length with its z (a graph without z
gets `z`); a lane's confidence is its score (1 where the graph has none); `topology_lclc[i, j]` is 1 for each
predicted edge i -> j and 0 elsewhere, so every edge counts at the devkit's 0.5 cut.
"""

from __future__ import annotations

import pickle
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from topogpt.data.scene.lane_graph import LaneGraph


def frame_token(name: str) -> tuple[str, str, str]:
    """(split, segment_id, timestamp) of a frame named "split/segment_id/timestamp" (`OpenLaneV2Index.graph`)."""
    parts = str(name).split("/")
    if len(parts) != 3 or not all(parts):
        raise ValueError(
            f"submission: frame name {name!r} is not 'split/segment_id/timestamp' (OpenLane-V2 frames are named so; "
            "predict on an OpenLaneV2DataModule, e.g. over an export of rendered frames)"
        )
    return parts[0], parts[1], parts[2]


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
        token = frame_token(g.name)
        if token in results:
            raise ValueError(f"submission: frame {'/'.join(token)} predicted twice")
        results[token] = {"predictions": frame_predictions(g, num_points, z)}
    return {"method": method, "e2e": True, "results": results}


def write_submission(path: str | Path, sub: dict) -> Path:
    """Pickle a submission (the devkit reads pickles); parent folders are made."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        pickle.dump(sub, f, protocol=pickle.HIGHEST_PROTOCOL)
    return path
