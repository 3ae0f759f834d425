"""Random lane frames for the metric tests and the benchmark: synthetic roads and real CARLA scenes.

Synthetic frames (`make_pairs`): curved multi-lane roads (clothoid-like, 2-4 lanes 3.5 m apart,
0-3 % grade), cut into lane segments chained by successor edges, with forks (a lane curving off the
end of a segment) and merges (a lane joining the start of one), placed at random in the OpenLane-V2 BEV box. Predictions
are the GT with perturbations: lanes dropped, jittered, split in two, reversed, false lanes added,
edges dropped / added, order shuffled.

Real frames (`carla_pairs`): the same perturbations applied to scenes of the prepared CARLA shards
(merged Lanelet2 lanes in the ego frame, K = 20 points resampled to the devkit's 11, a random road
grade for z); added lanes are real lanes from other scenes, moved a little.
"""

from __future__ import annotations

import numpy as np

from topogpt.data.scene.lane_graph import LaneGraph
from topogpt.metrics.functional.lane_level import resample_lanes_xy

BEV_X, BEV_Y = (-52.0, 52.0), (-32.0, 32.0)


def _curve(rng, start, heading, length, curvature0, dcurv, n=60):
    s = np.linspace(0.0, length, n)
    theta = heading + curvature0 * s + 0.5 * dcurv * s**2
    ds = np.diff(s, prepend=0.0)
    x = start[0] + np.cumsum(np.cos(theta) * ds)
    y = start[1] + np.cumsum(np.sin(theta) * ds)
    return np.stack([x, y], axis=1), theta


def _offset(xy, theta, d):
    normal = np.stack([-np.sin(theta), np.cos(theta)], axis=1)
    return xy + d * normal


def make_road(rng, k=11, spread=0.6):
    """One road: (lanes (M, k, 3), edges (E, 2)); it starts within `spread` times the BEV box."""
    length = rng.uniform(50, 110)
    start = np.array([rng.uniform(*BEV_X), rng.uniform(*BEV_Y)]) * spread
    heading = rng.uniform(-np.pi, np.pi)
    xy, theta = _curve(rng, start, heading, length, rng.normal(0, 0.01), rng.normal(0, 2e-4), n=200)
    grade = rng.uniform(-0.03, 0.03)
    z0 = rng.uniform(-1, 1)
    n_lanes = int(rng.integers(2, 5))
    cuts = np.sort(rng.choice(np.arange(30, 170), size=int(rng.integers(1, 4)), replace=False))
    bounds = np.concatenate([[0], cuts, [199]])
    lanes, edges = [], []
    index = {}
    for li in range(n_lanes):
        line = _offset(xy, theta, (li - (n_lanes - 1) / 2) * 3.5)
        z = z0 + grade * np.linspace(0, length, len(line))
        for si in range(len(bounds) - 1):
            a, b = bounds[si], bounds[si + 1]
            pts = np.concatenate([line[a : b + 1], z[a : b + 1, None]], axis=1)
            index[li, si] = len(lanes)
            lanes.append(pts)
            if si:
                edges.append((index[li, si - 1], index[li, si]))
    # forks: a lane curving off the end of a segment; merges: a lane joining the start of one
    for _ in range(int(rng.integers(0, 3))):
        li, si = int(rng.integers(n_lanes)), int(rng.integers(len(bounds) - 1))
        src = lanes[index[li, si]]
        d = src[-1, :2] - src[-2, :2]
        h = np.arctan2(d[1], d[0])
        branch, _ = _curve(rng, src[-1, :2], h, rng.uniform(15, 35), 0.0, rng.choice([-1, 1]) * 2e-3, n=40)
        bz = src[-1, 2] + np.zeros(len(branch))
        edges.append((index[li, si], len(lanes)))
        lanes.append(np.concatenate([np.vstack([src[-1:, :2], branch[1:]]), bz[:, None]], axis=1))
    for _ in range(int(rng.integers(0, 2))):
        li, si = int(rng.integers(n_lanes)), int(rng.integers(len(bounds) - 1))
        dst = lanes[index[li, si]]
        d = dst[1, :2] - dst[0, :2]
        h = np.arctan2(d[1], d[0]) + np.pi
        back, _ = _curve(rng, dst[0, :2], h, rng.uniform(15, 35), 0.0, rng.choice([-1, 1]) * 2e-3, n=40)
        back = back[::-1]
        bz = dst[0, 2] + np.zeros(len(back))
        edges.append((len(lanes), index[li, si]))
        lanes.append(np.concatenate([np.vstack([back[:-1], dst[:1, :2]]), bz[:, None]], axis=1))
    out = np.stack([resample_lanes_xy(p[None], k)[0] for p in lanes])
    return out, np.array(edges, dtype=np.int64).reshape(-1, 2)


def make_gt(rng, k=11, roads=None, spread=0.6):
    """A GT frame: lanes (G, k, 3), adjacency (G, G)."""
    roads = int(rng.integers(1, 3)) if roads is None else roads
    lanes, edges, off = [], [], 0
    for _ in range(roads):
        road, e = make_road(rng, k, spread)
        lanes.append(road)
        edges.append(e + off)
        off += len(road)
    lanes = np.concatenate(lanes)
    edges = np.concatenate(edges)
    topo = np.zeros((len(lanes), len(lanes)))
    topo[edges[:, 0], edges[:, 1]] = 1
    return lanes, topo


def perturb(rng, lanes, topo, k=11, strength=1.0, add_pool=None):
    """Predicted frame from a GT frame: (lanes (P, k, 3), adjacency (P, P)).

    add_pool: optional (N, k, 3) lanes to draw the false additions from (default: new synthetic roads).
    """
    g = len(lanes)
    keep = rng.random(g) > 0.15 * strength
    pieces, origin = [], []  # origin: (gt index, part) for edges
    for i in np.flatnonzero(keep):
        p = lanes[i].copy()
        p[:, :2] += rng.normal(0, rng.choice([0.05, 0.3, 0.8, 1.5]) * strength, size=2)
        p += rng.normal(0, 0.1 * strength, size=p.shape) * np.array([1, 1, 0.3])
        r = rng.random()
        if r < 0.1 * strength:  # split in two
            mid = k // 2
            for part, seg in enumerate((p[: mid + 1], p[mid:])):
                pieces.append(resample_lanes_xy(seg[None], k)[0])
                origin.append((i, part, 2))
            continue
        if r < 0.17 * strength:  # reversed
            p = p[::-1].copy()
        pieces.append(p)
        origin.append((i, 0, 1))
    n_add = int(rng.integers(0, 4 * strength + 1))
    for _ in range(n_add):
        if add_pool is not None and len(add_pool):
            lane = add_pool[int(rng.integers(len(add_pool)))]
        else:
            road, _ = make_road(rng, k)
            lane = road[int(rng.integers(len(road)))]
        pieces.append(lane + np.array([rng.normal(0, 3), rng.normal(0, 3), 0]))
        origin.append((-1, 0, 1))
    p = len(pieces)
    ptopo = np.zeros((p, p))
    for a, (ga, pa, na) in enumerate(origin):
        for b, (gb, pb, _nb) in enumerate(origin):
            if ga >= 0 and ga == gb and pb == pa + 1:
                ptopo[a, b] = 1
            elif ga >= 0 and gb >= 0 and topo[ga, gb] and pa == na - 1 and pb == 0:
                ptopo[a, b] = 1
    flip = rng.random((p, p)) < 0.01 * strength
    ptopo = np.where(flip, 1 - ptopo, ptopo)
    np.fill_diagonal(ptopo, 0)
    perm = rng.permutation(p)
    lanes_out = np.stack(pieces)[perm] if p else np.zeros((0, k, 3))
    return lanes_out, ptopo[np.ix_(perm, perm)]


def to_graph(lanes, topo, scores=None, name=""):
    """Arrays -> LaneGraph (xy, z, edges from the adjacency)."""
    edges = np.argwhere(np.asarray(topo) > 0.5)
    return LaneGraph(lanes[..., :2], edges, z=lanes[..., 2], scores=scores, name=name)


def make_pairs(seed, n, k=11, strength=1.0):
    """n (gt_lanes, gt_topo, pred_lanes, pred_topo) frames."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        gl, gt = make_gt(rng, k)
        pl, pt = perturb(rng, gl, gt, k, strength)
        out.append((gl, gt, pl, pt))
    return out


def graph_to_frame(graph, rng, k=11):
    """A real scene as a GT frame: lanes (G, k, 3) with a random road grade for z, adjacency (G, G)."""
    xy = resample_lanes_xy(graph.lanes.astype(np.float64), k)
    grade = rng.uniform(-0.03, 0.03, size=2)
    z = rng.uniform(-1, 1) + xy @ grade
    return np.concatenate([xy, z[..., None]], axis=-1), graph.adjacency().astype(np.float64)


def carla_pairs(scenes, seed, n, k=11, strength=1.0, min_lanes=2):
    """n (gt_lanes, gt_topo, pred_lanes, pred_topo) frames cut from real scenes (LaneGraphs).

    Scenes with fewer than `min_lanes` lanes are passed over; scenes are cycled when n exceeds them
    (each visit draws new perturbations and a new grade).
    """
    rng = np.random.default_rng(seed)
    scenes = [g for g in scenes if g.num_lanes >= min_lanes]
    if not scenes:
        raise ValueError(f"carla_pairs: no scene with >= {min_lanes} lanes")
    pool = np.concatenate([resample_lanes_xy(g.lanes.astype(np.float64), k) for g in scenes])
    pool = np.concatenate([pool, np.zeros(pool.shape[:2] + (1,))], axis=-1)
    order = rng.permutation(len(scenes))
    out = []
    for i in range(n):
        gl, gt = graph_to_frame(scenes[order[i % len(scenes)]], rng, k)
        pl, pt = perturb(rng, gl, gt, k, strength, add_pool=pool)
        out.append((gl, gt, pl, pt))
    return out


def box_frames(seed, n, k=11):
    """n (gt_lanes, gt_topo, pred_lanes, pred_topo) frames over the OpenLane-V2 box and beyond.

    For the comparison with CGNet's evaluator (`cgnet_oracle.py`): roads start anywhere from near
    the ego (inside CGNet's 30 m x 60 m window) to the whole box, and run 50-110 m, so lanes reach
    the box edge (x +-50 m, y +-25 m) and beyond; forks, merges and the perturbations of `perturb`.
    """
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        gl, gt = make_gt(rng, k, spread=float(rng.choice([0.15, 0.4, 0.7, 1.0])))
        pl, pt = perturb(rng, gl, gt, k, strength=float(rng.choice([0.3, 0.7, 1.0])))
        out.append((gl, gt, pl, pt))
    return out
