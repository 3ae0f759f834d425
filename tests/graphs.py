"""Random lane-graph generators for property tests (hypothesis) and fixtures.

Graphs are built the way merged map scenes look: smooth lanes, chains of lanes that share their
junction point exactly, forks branching off a junction.
"""

from __future__ import annotations

import numpy as np
from hypothesis import strategies as st

from topogpt.data.scene.geometry import evaluate_bezier, resample_lanes
from topogpt.data.scene.lane_graph import LaneGraph


def smooth_path(rng: np.random.Generator, start: np.ndarray, heading: float, length: float, n: int = 60) -> np.ndarray:
    """A smooth curve of about `length` metres from `start` with initial `heading`."""
    turn = rng.uniform(-1.2, 1.2)
    h1 = heading + turn
    end = start + length * np.array([np.cos(heading + turn / 2), np.sin(heading + turn / 2)])
    d = length / 3
    ctrl = np.stack(
        [
            start,
            start + d * np.array([np.cos(heading), np.sin(heading)]),
            end - d * np.array([np.cos(h1), np.sin(h1)]),
            end,
        ]
    )
    return evaluate_bezier(ctrl[None], n)[0]


def random_graph(
    seed: int,
    n_chains: int = 4,
    box: tuple[float, float] = (40.0, 24.0),
    length: tuple[float, float] = (8.0, 30.0),
    k: int = 20,
    forks: bool = True,
) -> LaneGraph:
    """Chains of 1-3 connected lanes (plus forks) starting inside +-box; lane points may leave the box."""
    rng = np.random.default_rng(seed)
    lanes: list[np.ndarray] = []
    edges: list[tuple[int, int]] = []
    for _ in range(n_chains):
        start = rng.uniform(-1, 1, 2) * np.asarray(box)
        heading = rng.uniform(-np.pi, np.pi)
        prev = -1
        for _ in range(int(rng.integers(1, 4))):
            path = smooth_path(rng, start, heading, rng.uniform(*length))
            lanes.append(path)
            idx = len(lanes) - 1
            if prev >= 0:
                edges.append((prev, idx))
                if forks and rng.random() < 0.3:  # a fork from the same junction
                    fork = smooth_path(rng, start, heading + rng.uniform(-0.8, 0.8), rng.uniform(*length))
                    lanes.append(fork)
                    edges.append((prev, len(lanes) - 1))
            prev = idx
            tail = path[-1] - path[-2]
            start, heading = path[-1].copy(), float(np.arctan2(tail[1], tail[0]))
    res = resample_lanes(np.stack(lanes), k).astype(np.float32)
    # Successors start exactly where their predecessor ends (as after instance merging).
    for a, b in edges:
        res[b, 0] = res[a, -1]
    return LaneGraph(res, edges, name=f"random_graph(seed={seed})")


def inside_graph(seed: int, **kw) -> LaneGraph:
    """A random graph cropped to the default BEV range."""
    return random_graph(seed, **kw).crop((-52.0, 52.0), (-32.0, 32.0))


seeds = st.integers(min_value=0, max_value=2**31 - 1)
