"""Vectorised lane geometry: arc-length resampling, cubic Bezier fit/evaluation, Frechet and Chamfer distances.

The one owner of these: the scene ops (LaneGraph), the renderer and the metrics call the resampler
(`resample_polylines`, with `resample_lanes` and `resample_flat` on top) and the Frechet distance
(`discrete_frechet`, with `frechet_distance` on top) from here.

Everything works on whole batches at once: (M, K, 2) arrays of M polylines with K points each, or a
flat point array plus offsets for polylines of different lengths. No Python loop runs over lanes or
points; the only loops are over the anti-diagonals of the Frechet recursion (K1 + K2 - 1 steps, each
vectorised over all pairs).

Shape letters (docs/design.md): M lanes, K points per lane, P pairs of lanes, C = 2 or 3 coordinates.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Literal

import numpy as np

BezierParam = Literal["uniform", "chord", "refined"]

#: Bernstein basis of the cubic Bezier curve as a function of t, columns b0..b3.
_BINOM3 = np.array([1.0, 3.0, 3.0, 1.0])


@lru_cache(maxsize=64)
def unit_steps(k: int) -> np.ndarray:
    """linspace(0, 1, k), cached (read-only): a hot constant of resampling and Bezier evaluation."""
    out = np.linspace(0.0, 1.0, k)
    out.setflags(write=False)
    return out


def cumulative_length(lanes: np.ndarray) -> np.ndarray:
    """Cumulative arc length along each polyline.

    Args:
        lanes: (M, K, C) polylines.

    Returns:
        (M, K) arc length from the first point, metres; column 0 is 0.
    """
    step = np.diff(lanes[..., :2], axis=1)
    seg = np.hypot(step[..., 0], step[..., 1])  # (M, K-1)
    out = np.zeros(lanes.shape[:2], dtype=np.float64)
    np.cumsum(seg, axis=1, out=out[:, 1:])
    return out


#: How a resampler sums arc length (in the x-y plane) along flat polylines. All three give the same lengths up to
#: rounding; each caller keeps the arithmetic it always had, so that its outputs stay the same bits (issue 28):
#: "hypot": np.hypot segment lengths, one running sum over all polylines (LaneGraph, the shards, the export);
#: "norm": np.linalg.norm segment lengths, one running sum (the renderer's boundary samples, `resample_flat`);
#: "norm_per_line": np.linalg.norm segment lengths, a running sum that restarts on every polyline (the metrics).
ArcSum = Literal["hypot", "norm", "norm_per_line"]


def resample_lanes(lanes: np.ndarray, k: int, arc: ArcSum = "hypot") -> np.ndarray:
    """Resample M polylines of K0 points to k points spaced uniformly in arc length.

    Endpoints are kept exactly. A zero-length polyline comes back as k copies of its first point.

    Args:
        lanes: (M, K0, C) polylines, K0 >= 2.
        k: points per lane wanted, >= 2.
        arc: how arc length is summed (`ArcSum`).

    Returns:
        (M, k, C) array of the input dtype.
    """
    lanes = np.asarray(lanes)
    if lanes.ndim != 3 or lanes.shape[1] < 2:
        raise ValueError(f"resample_lanes: expected (M, K>=2, C) lanes, got shape {lanes.shape}")
    m, k0, c = lanes.shape
    offsets = np.arange(m + 1, dtype=np.int64) * k0
    return resample_polylines(lanes.reshape(m * k0, c), offsets, k, arc).astype(lanes.dtype, copy=False)


def resample_polylines(points: np.ndarray, offsets: np.ndarray, k: int, arc: ArcSum = "hypot") -> np.ndarray:
    """Resample polylines of different lengths, stored flat, to k points each (uniform arc length).

    The one resampler of the project: `resample_lanes`, `resample_flat`, LaneGraph and the metrics all
    come here. Arc length runs in the x-y plane; further coordinates (z) are interpolated alike.

    Args:
        points: (sum K_i, C) all polylines' points, one after another.
        offsets: (M + 1,) start index of each polyline in `points`, last entry = len(points);
            every polyline needs at least 2 points.
        k: points per output lane, >= 2.
        arc: how arc length is summed (`ArcSum`).

    Returns:
        (M, k, C) float64 resampled lanes, endpoints exact.
    """
    if k < 2:
        raise ValueError(f"resample: k must be >= 2, got {k}")
    points = np.asarray(points, dtype=np.float64)
    offsets = np.asarray(offsets, dtype=np.int64)
    m = len(offsets) - 1
    if m == 0:
        return np.zeros((0, k, points.shape[-1]), dtype=np.float64)
    cum = arc_lengths(points, offsets, arc)  # (N,)
    first, last = offsets[:-1], offsets[1:] - 1
    start = cum[first]  # (M,)
    length = cum[last] - start  # (M,)
    target = start[:, None] + length[:, None] * unit_steps(k)[None, :]  # (M, k)
    j, w = _locate(cum, offsets, np.repeat(np.arange(m), k), target.ravel())  # (M k,) each
    w = w[:, None]
    out = (points[j] * (1.0 - w) + points[j + 1] * w).reshape(m, k, -1)  # (M k, C) -> (M, k, C)
    out[:, 0] = points[first]
    out[:, -1] = points[last]
    return out


def resample_flat(points: np.ndarray, counts: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Polylines given flat ((P, 2) points, (n,) point counts >= 2) resampled every `step` metres of arc,
    both ends kept, all at once. Returns (points (Q, 2), (n,) new counts).

    Polyline i gets max(2, ceil(L_i / step) + 1) points at arc lengths L_i j / (n_i - 1), written
    p + f (q - p) and its ends not overwritten: the renderer's arithmetic, kept bit for bit ("norm" arc).
    """
    points = np.asarray(points, dtype=np.float64)
    counts = np.asarray(counts, np.int64)
    n = len(counts)
    if n == 0:
        return np.zeros((0, points.shape[-1])), np.zeros(0, np.int64)
    offsets = np.concatenate([[0], np.cumsum(counts)])
    arc = arc_lengths(points, offsets, "norm")
    first, last = offsets[:-1], offsets[1:] - 1
    start, total = arc[first], arc[last] - arc[first]
    new = np.maximum(2, np.ceil(total / step).astype(np.int64) + 1)
    owner = np.repeat(np.arange(n), new)
    j = np.arange(new.sum()) - np.repeat(np.cumsum(new) - new, new)
    target = start[owner] + total[owner] * j / (new[owner] - 1)
    k, f = _locate(arc, offsets, owner, target)
    out = points[k] + f[:, None] * (points[k + 1] - points[k])
    return out, new


def arc_lengths(points: np.ndarray, offsets: np.ndarray, arc: ArcSum = "hypot") -> np.ndarray:
    """Running arc length in the x-y plane at every point of flat polylines.

    Args:
        points: (N, C) the polylines' points, one polyline after another.
        offsets: (M + 1,) start of each polyline in `points`, last entry N; at least 2 points each.
        arc: how the lengths are summed (`ArcSum`).

    Returns:
        (N,) float64: 0 at the first point, then the length up to each point, over all polylines so far
        ("hypot", "norm"; a step from one polyline to the next counts 0) or along its own ("norm_per_line").
    """
    counts = np.diff(offsets)
    if (counts < 2).any():
        raise ValueError(f"resample: every polyline needs >= 2 points, got counts {counts[counts < 2][:5]}")
    step = np.diff(points[:, :2], axis=0)
    seg = np.hypot(step[:, 0], step[:, 1]) if arc == "hypot" else np.linalg.norm(step, axis=-1)  # (N-1,)
    seg[offsets[1:-1] - 1] = 0.0
    inc = np.concatenate([[0.0], seg])  # (N,) length of the step that ends at each point
    if arc != "norm_per_line":
        return np.cumsum(inc)
    line = np.repeat(np.arange(len(counts)), counts)  # (N,) polyline of each point
    col = np.arange(len(points)) - offsets[line]
    rows = np.zeros((len(counts), int(counts.max())))  # (M, K_max): each polyline's steps, summed in order
    rows[line, col] = inc
    return np.cumsum(rows, axis=1)[line, col]


def _locate(cum: np.ndarray, offsets: np.ndarray, owner: np.ndarray, target: np.ndarray) -> tuple:
    """Segment j (points j, j + 1) of flat polylines holding each target arc length, and the weight there.

    Args:
        cum: (N,) `arc_lengths` of the polylines.
        offsets: (M + 1,) their offsets.
        owner: (Q,) polyline of each target.
        target: (Q,) arc lengths, on the scale of `cum`.

    Returns:
        (Q,) int64 j with cum[j] <= target < cum[j + 1] inside the owner's polyline (clipped to its first
        and last segment), and (Q,) weights (target - cum[j]) / (cum[j + 1] - cum[j]) in [0, 1] (0 on a
        zero-length segment).
    """
    line = np.repeat(np.arange(len(offsets) - 1), np.diff(offsets))  # (N,)
    # (polyline, arc length) pairs searched at once: complex numbers order by real, then imaginary part,
    # so j stays inside its polyline whether the running sum spans all polylines or restarts on each.
    j = np.searchsorted(line + 1j * cum, owner + 1j * target, side="right") - 1
    j = np.clip(j, offsets[:-1][owner], offsets[1:][owner] - 2)
    span = cum[j + 1] - cum[j]
    w = np.clip(np.divide(target - cum[j], span, out=np.zeros_like(target), where=span > 0), 0.0, 1.0)
    return j, w


def polyline_lengths(points: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """(M,) x-y length of each flat polyline (`points` (N, C), `offsets` (M + 1,), polylines of >= 1 point)."""
    seg = np.linalg.norm(np.diff(points[:, :2], axis=0), axis=-1)
    seg[offsets[1:-1] - 1] = 0.0
    return np.add.reduceat(np.append(seg, 0.0), offsets[:-1]) if len(seg) else np.zeros(len(offsets) - 1)


def bernstein(t: np.ndarray) -> np.ndarray:
    """Cubic Bernstein basis.

    Args:
        t: (...,) curve parameters in [0, 1].

    Returns:
        (..., 4) basis values b0..b3.
    """
    t = np.asarray(t, dtype=np.float64)[..., None]
    i = np.arange(4)
    return _BINOM3 * t**i * (1.0 - t) ** (3 - i)


def evaluate_bezier(ctrl: np.ndarray, k: int | np.ndarray) -> np.ndarray:
    """Evaluate cubic Bezier curves.

    Args:
        ctrl: (M, 4, C) control points.
        k: number of uniformly spaced parameters in [0, 1], or a (k,) / (M, k) array of parameters.

    Returns:
        (M, k, C) points on the curves.
    """
    t = unit_steps(int(k)) if np.isscalar(k) else np.asarray(k, dtype=np.float64)
    basis = bernstein(t)  # (k, 4) or (M, k, 4)
    if basis.ndim == 2:
        return np.einsum("kb,mbc->mkc", basis, ctrl)
    return np.einsum("mkb,mbc->mkc", basis, ctrl)


def _chord_params(lanes: np.ndarray) -> np.ndarray:
    cum = cumulative_length(lanes)  # (M, K)
    total = cum[:, -1:]
    uniform = np.broadcast_to(unit_steps(lanes.shape[1]), cum.shape)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(total > 0, cum / np.where(total > 0, total, 1.0), uniform)


def _solve_inner(lanes: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Least-squares c1, c2 for fixed c0 = p_first, c3 = p_last at parameters t.

    The 2x2 normal equations of all M lanes are solved at once in closed form (Cramer's rule);
    a degenerate system (all t equal) puts c1, c2 on the chord at 1/3 and 2/3.
    """
    mt = 1.0 - t
    b0, b1, b2, b3 = mt**3, 3.0 * mt * mt * t, 3.0 * mt * t * t, t**3  # (M, K) each
    p0, p3 = lanes[:, :1], lanes[:, -1:]  # (M, 1, C)
    resid = lanes - b0[..., None] * p0 - b3[..., None] * p3  # (M, K, C)
    a11, a12, a22 = (b1 * b1).sum(1), (b1 * b2).sum(1), (b2 * b2).sum(1)  # (M,)
    r1 = (b1[..., None] * resid).sum(1)  # (M, C)
    r2 = (b2[..., None] * resid).sum(1)
    det = a11 * a22 - a12 * a12
    ok = np.abs(det) > 1e-12 * np.maximum(a11 * a22, 1e-30)
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)[:, None]
    c1 = (a22[:, None] * r1 - a12[:, None] * r2) * inv
    c2 = (a11[:, None] * r2 - a12[:, None] * r1) * inv
    chord = p3[:, 0] - p0[:, 0]
    c1 = np.where(ok[:, None], c1, p0[:, 0] + chord / 3.0)
    c2 = np.where(ok[:, None], c2, p0[:, 0] + 2.0 * chord / 3.0)
    return np.stack([p0[:, 0], c1, c2, p3[:, 0]], axis=1)  # (M, 4, C)


def fit_bezier(
    lanes: np.ndarray, param: BezierParam = "chord", t: np.ndarray | None = None, iterations: int = 4
) -> np.ndarray:
    """Fit a cubic Bezier to every lane with fixed endpoints (c0 = p_1, c3 = p_K) by least squares.

    The inner control points c1, c2 of all M lanes come from one batched 2x2 normal-equation solve.
    Parameterisations:

    - ``"uniform"``: t_i = i / (K - 1).
    - ``"chord"``: t_i = cumulative polyline length / total length (for arc-length resampled lanes this
      equals "uniform").
    - ``"refined"``: start from "chord", then ``iterations`` rounds of Hoschek parameter correction
      (one Newton step per point towards its foot point on the current curve, then refit).

    Default ``"chord"``, chosen by measured fit error: on 200 smooth lanes (10-80 m, up to 90 deg
    of turn) resampled to K = 20 by arc length, the mean distance of the input points to the fitted
    curve is 0.0202 m for "chord", 0.0202 m for "uniform" and 0.0215 m for "refined" (max 0.235 /
    0.234 / 0.168 m): the correction lowers the worst point but not the mean, and costs 5 extra
    solves. Exact cubic Bezier samples at known parameters are recovered to ~1e-10 m by passing
    those parameters (``t=`` or ``param="uniform"`` for uniform samples).

    Args:
        lanes: (M, K, C) polylines, K >= 2.
        param: parameterisation, see above. Ignored when `t` is given.
        t: optional (K,) or (M, K) explicit parameters.
        iterations: parameter-correction rounds for "refined".

    Returns:
        (M, 4, C) float64 control points.
    """
    lanes = np.asarray(lanes, dtype=np.float64)
    if lanes.ndim != 3 or lanes.shape[1] < 2:
        raise ValueError(f"fit_bezier: expected (M, K>=2, C) lanes, got shape {lanes.shape}")
    m, k, _ = lanes.shape
    if t is not None:
        t = np.broadcast_to(np.asarray(t, dtype=np.float64), (m, k))
        return _solve_inner(lanes, t)
    if param == "uniform":
        t = np.broadcast_to(unit_steps(k), (m, k))
    elif param in ("chord", "refined"):
        t = _chord_params(lanes)
    else:
        raise ValueError(f"fit_bezier: unknown param {param!r} (uniform | chord | refined)")
    ctrl = _solve_inner(lanes, t)
    if param != "refined" or k < 4:
        return ctrl
    for _ in range(iterations):
        t = _newton_params(ctrl, lanes, t)
        ctrl = _solve_inner(lanes, t)
    return ctrl


def _newton_params(ctrl: np.ndarray, lanes: np.ndarray, t: np.ndarray) -> np.ndarray:
    """One Newton step of each point's parameter towards its closest point on the curve (endpoints fixed)."""
    d1 = 3.0 * np.diff(ctrl, axis=1)  # (M, 3, C) derivative control points
    d2 = 2.0 * np.diff(d1, axis=1)  # (M, 2, C)
    tt = t[..., None]
    b = bernstein(t)  # (M, K, 4)
    q = np.einsum("mkb,mbc->mkc", b, ctrl)
    b2 = np.stack([(1 - t) ** 2, 2 * t * (1 - t), t**2], axis=-1)  # (M, K, 3)
    q1 = np.einsum("mkb,mbc->mkc", b2, d1)
    q2 = d2[:, :1] * (1 - tt) + d2[:, 1:] * tt  # (M, K, C)
    diff = q - lanes
    num = (diff * q1).sum(-1)
    den = (q1 * q1).sum(-1) + (diff * q2).sum(-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        step = np.where(np.abs(den) > 1e-12, num / np.where(np.abs(den) > 1e-12, den, 1.0), 0.0)
    t_new = np.clip(t - step, 0.0, 1.0)
    t_new[:, 0], t_new[:, -1] = 0.0, 1.0
    # Keep parameters ordered along the lane, which Newton steps on sharp curves can break.
    return np.maximum.accumulate(t_new, axis=1)


def pairwise_point_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Euclidean distances between all points of paired polylines.

    Args:
        a: (P, K1, C) and b: (P, K2, C).

    Returns:
        (P, K1, K2) distances.
    """
    return np.linalg.norm(a[:, :, None, :] - b[:, None, :, :], axis=-1)


def frechet_distance(a: np.ndarray, b: np.ndarray, dist: np.ndarray | None = None) -> np.ndarray:
    """Discrete Frechet distance (Eiter & Mannila 1994) between paired polylines; direction matters.

    Args:
        a: (P, K1, C) polylines.
        b: (P, K2, C) polylines.
        dist: optional precomputed (P, K1, K2) point distances.

    Returns:
        (P,) distances, of the dtype of the point distances (`discrete_frechet` of them).
    """
    d = pairwise_point_distances(a, b) if dist is None else dist
    # the recursion only selects entries of d (min / max), so the float64 result casts back exactly
    return discrete_frechet(d).astype(d.dtype, copy=False)


def discrete_frechet(dist: np.ndarray) -> np.ndarray:
    """Discrete Frechet distance (Eiter-Mannila) from point distances, vectorised over pairs.

    The recursion ca[i, j] = max(min(ca[i-1, j], ca[i, j-1], ca[i-1, j-1]), d[i, j]) runs over the
    K1 + K2 - 1 anti-diagonals, stored skewed (diagonal s holds entries i = 0..K1-1, j = s - i, inf
    outside the table), so each step is three shifted slices; values are those of the plain recursion.

    Args:
        dist: (Q, K1, K2) point distances.

    Returns:
        (Q,) float64 distances.
    """
    q, k1, k2 = dist.shape
    if q == 0:
        return np.zeros(0)
    n_diag = k1 + k2 - 1
    i = np.arange(k1)
    j = np.arange(n_diag)[:, None] - i[None, :]  # (S, K1)
    ok = (j >= 0) & (j < k2)
    skew = np.where(ok[None], dist[:, i[None, :], np.clip(j, 0, k2 - 1)], np.inf)  # (Q, S, K1), inf off-table
    # Buffers hold a diagonal in columns 1..K1 and inf in column 0, so "index i - 1" is a view.
    prev2 = np.full((q, k1 + 1), np.inf)  # diagonal s-2
    prev = np.full((q, k1 + 1), np.inf)  # diagonal s-1
    prev[:, 1] = dist[:, 0, 0]
    cur = np.full((q, k1 + 1), np.inf)
    for s in range(1, n_diag):
        # min over (i-1, j) = prev[i-1], (i, j-1) = prev[i], (i-1, j-1) = prev2[i-1]; then max with d
        np.minimum(prev[:, :-1], prev[:, 1:], out=cur[:, 1:])
        np.minimum(cur[:, 1:], prev2[:, :-1], out=cur[:, 1:])
        np.maximum(cur[:, 1:], skew[:, s], out=cur[:, 1:])  # off-table entries: max(., inf) = inf
        prev2, prev, cur = prev, cur, prev2
    return prev[:, k1].copy()


def chamfer_distance(a: np.ndarray, b: np.ndarray, dist: np.ndarray | None = None) -> np.ndarray:
    """Symmetric Chamfer distance: mean of the two directed mean nearest-point distances.

    Args:
        a: (P, K1, C) polylines.
        b: (P, K2, C) polylines.
        dist: optional precomputed (P, K1, K2) point distances.

    Returns:
        (P,) distances.
    """
    d = pairwise_point_distances(a, b) if dist is None else dist
    return 0.5 * (d.min(axis=2).mean(axis=1) + d.min(axis=1).mean(axis=1))


def clip_polylines(
    lanes: np.ndarray,
    z: np.ndarray | None,
    x_range: tuple[float, float],
    y_range: tuple[float, float],
    inside: np.ndarray,
) -> tuple[tuple[np.ndarray, np.ndarray], np.ndarray]:
    """Liang-Barsky clip of every segment of (M, K, 2) polylines to a box, split into inside pieces.

    `inside` (M, K) marks the points inside the box; only segments with an endpoint outside are clipped.

    Returns:
        ((flat points (N, C), offsets (P + 1,)), piece_lane (P,)) with pieces grouped by lane in travel order.
    """
    pts = lanes.astype(np.float64)
    if z is not None:
        pts = np.concatenate([pts, z[..., None].astype(np.float64)], axis=-1)
    a, b = pts[:, :-1], pts[:, 1:]  # (M, S, C)
    d = b - a
    m, s, c = a.shape
    (x0, x1), (y0, y1) = x_range, y_range
    valid = inside[:, :-1] & inside[:, 1:]  # (M, S) segments entirely inside: t in [0, 1]
    t0 = np.zeros((m, s))
    t1 = np.ones((m, s))
    cm, cs = np.nonzero(~valid)
    ca, cd = a[cm, cs], d[cm, cs]  # (C', C) segments that cross or lie outside
    p = np.stack([-cd[:, 0], cd[:, 0], -cd[:, 1], cd[:, 1]], axis=-1)  # (C', 4)
    q = np.stack([ca[:, 0] - x0, x1 - ca[:, 0], ca[:, 1] - y0, y1 - ca[:, 1]], axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = q / p
    lo = np.maximum(np.max(np.where(p < 0, r, 0.0), axis=-1), 0.0)
    hi = np.minimum(np.min(np.where(p > 0, r, 1.0), axis=-1), 1.0)
    parallel_out = ((p == 0) & (q < 0)).any(axis=-1)
    t0[cm, cs], t1[cm, cs] = lo, hi
    valid[cm, cs] = (lo <= hi) & ~parallel_out
    # A segment continues the previous piece when both are valid and meet at an inside vertex.
    cont = np.zeros((m, s), bool)
    cont[:, 1:] = valid[:, 1:] & valid[:, :-1] & (t0[:, 1:] == 0.0) & (t1[:, :-1] == 1.0)
    begins = valid & ~cont
    vm, vs = np.nonzero(valid)  # row-major: grouped by lane, in travel order
    begin_v = begins[vm, vs]
    start_pts = a[vm, vs] + t0[vm, vs, None] * d[vm, vs]
    end_pts = a[vm, vs] + t1[vm, vs, None] * d[vm, vs]
    emit = np.stack([begin_v, np.ones_like(begin_v)], axis=1).reshape(-1)  # (2V,)
    both = np.stack([start_pts, end_pts], axis=1).reshape(-1, c)  # (2V, C)
    flat = both[emit]
    piece_of_point = np.repeat(np.cumsum(begin_v) - 1, 1 + begin_v.astype(np.int64))
    n_piece = int(begin_v.sum())
    counts = np.bincount(piece_of_point, minlength=n_piece) if n_piece else np.zeros(0, np.int64)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    piece_lane = vm[begin_v]
    return (flat, offsets), piece_lane
