"""Lane-pair distances of the lane-level metrics: the OpenLane-V2 devkit's `pairwise` (Chamfer mask, then
discrete Frechet, both relaxed by the GT lane's distance to the ego), for many frames at once.

Definitions: docs/metrics.md, "Lane level", steps 1-3; the matching and the metrics on top:
`topogpt.metrics.functional.lane_level`, which re-exports the public names. The Frechet recursion is
`topogpt.data.scene.geometry.discrete_frechet`, the project's one. Speed without changing a
value: frames are batched (a few array operations per batch of frames, at most `PAIR_BUDGET` lane pairs),
and point distances are computed only for lane pairs whose bounding boxes leave the Chamfer mask possible
(the numbers are those of the devkit's `cdist`).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from topogpt.data.scene.geometry import discrete_frechet

#: Distance thresholds of the matching, metres (devkit THRESHOLDS_FRECHET).
THRESHOLDS: tuple[float, ...] = (1.0, 2.0, 3.0)
#: Distance given to pairs the Chamfer mask rules out (devkit `pairwise`).
FILL_DISTANCE = 1024.0

#: Most lane pairs scored in one batch of frames (bounds the (Q, Kg, Kp) point-distance arrays).
PAIR_BUDGET = 32768


def lane_distance_matrix(
    gt: np.ndarray, pred: np.ndarray, mask_threshold: float = THRESHOLDS[-1], fill: float = FILL_DISTANCE
) -> np.ndarray:
    """Relaxed, Chamfer-masked discrete Frechet distances between GT and predicted lanes (devkit `pairwise`).

    Rules (docs/metrics.md lane level 1-3): f_g = max(0.5, 1 - 0.005 * min_k |gt_g[k]|); Chamfer (GT's last
    point dropped when it equals its first) times f_g masks the pairs; masked pairs get the Frechet
    distance times f_g, the others `fill`.

    Args:
        gt: (G, Kg, C) GT lanes.
        pred: (P, Kp, C) predicted lanes.
        mask_threshold: relaxed Chamfer distance below which a pair gets a Frechet value.
        fill: distance of the other pairs.

    Returns:
        (G, P) float64 distances.
    """
    return lane_distance_matrices([gt], [pred], mask_threshold, fill)[0]


def lane_distance_matrices(
    gts: Sequence[np.ndarray],
    preds: Sequence[np.ndarray],
    mask_threshold: float = THRESHOLDS[-1],
    fill: float = FILL_DISTANCE,
) -> list[np.ndarray]:
    """`lane_distance_matrix` of many frames at once (batched: a few array operations per batch of frames).

    Args:
        gts: per frame, (G_f, Kg, C) GT lanes.
        preds: per frame, (P_f, Kp, C) predicted lanes.
        mask_threshold: relaxed Chamfer distance below which a pair gets a Frechet value.
        fill: distance of the other pairs.

    Returns:
        Per frame, (G_f, P_f) float64 distances.
    """
    gts, preds = _frames_lanes(gts, preds)
    out = [np.full((len(g), len(p)), fill, dtype=np.float64) for g, p in zip(gts, preds, strict=True)]
    for pairs in _pair_batches(gts, preds, mask_threshold, fill):
        for f, block in zip(pairs.frames, pairs.blocks(), strict=True):
            out[f] = block.T.copy()
    return out


def _frames_lanes(gts: Sequence[np.ndarray], preds: Sequence[np.ndarray]) -> tuple[list, list]:
    """float64 lane arrays of every frame, checked: (N, K, C), GT and prediction with the same C."""
    if len(gts) != len(preds):
        raise ValueError(f"lane level: got {len(gts)} GT frames and {len(preds)} predicted frames")
    gts = [np.asarray(g, dtype=np.float64) for g in gts]
    preds = [np.asarray(p, dtype=np.float64) for p in preds]
    for f, (g, p) in enumerate(zip(gts, preds, strict=True)):
        for name, a in (("GT", g), ("predicted", p)):
            if len(a) and a.ndim != 3:
                raise ValueError(f"lane level: frame {f}: {name} lanes must be (N, K, C), got shape {a.shape}")
        if len(g) and len(p) and g.shape[-1] != p.shape[-1]:
            raise ValueError(
                f"lane level: frame {f}: GT points have {g.shape[-1]} coordinates, predicted {p.shape[-1]}"
            )
    return gts, preds


@dataclass
class _PairBatch:
    """The lane pairs of a batch of frames and their distances.

    Frame f's pairs are its (P_f, G_f) matrix, row-major (prediction-major), at `start[i]` of `dist`.
    """

    frames: list[int]  # indices of the frames in the caller's lists
    num_gt: np.ndarray  # (F,)
    num_pred: np.ndarray  # (F,)
    start: np.ndarray  # (F,)
    dist: np.ndarray  # (N,)

    def blocks(self) -> list[np.ndarray]:
        """Per frame, its (P_f, G_f) block of `dist` (views)."""
        return [
            self.dist[s : s + p * g].reshape(p, g)
            for s, g, p in zip(self.start.tolist(), self.num_gt.tolist(), self.num_pred.tolist(), strict=True)
        ]


def _pair_batches(gts: list, preds: list, mask_threshold: float, fill: float) -> Iterator[_PairBatch]:
    """Distances of every frame with GT and predicted lanes, in batches of frames with the same point shapes."""
    groups: dict[tuple, list[int]] = {}
    for f, (g, p) in enumerate(zip(gts, preds, strict=True)):
        if len(g) and len(p):
            groups.setdefault((g.shape[1:], p.shape[1:]), []).append(f)
    for frames in groups.values():
        batch: list[int] = []
        size = 0
        for f in frames:
            n = len(gts[f]) * len(preds[f])
            if batch and size + n > PAIR_BUDGET:
                yield _batch_distances(batch, gts, preds, mask_threshold, fill)
                batch, size = [], 0
            batch.append(f)
            size += n
        if batch:
            yield _batch_distances(batch, gts, preds, mask_threshold, fill)


def _offsets(counts: np.ndarray) -> np.ndarray:
    """Start of each run of `counts` in a concatenation."""
    return np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)


def _batch_distances(frames: list[int], gts: list, preds: list, mask_threshold: float, fill: float) -> _PairBatch:
    """Devkit `pairwise` distances of a batch of frames (docs/metrics.md lane level 1-3).

    Point distances are computed only for the pairs that the distance between their bounding boxes
    (a lower bound of the Chamfer distance) leaves possible; those get exactly the numbers of the
    devkit's per-pair `cdist` calls, so no value depends on the pruning or on the batch.
    """
    gt = np.concatenate([gts[f] for f in frames])  # (nG, Kg, C)
    pred = np.concatenate([preds[f] for f in frames])  # (nP, Kp, C)
    num_gt = np.array([len(gts[f]) for f in frames], dtype=np.int64)
    num_pred = np.array([len(preds[f]) for f in frames], dtype=np.int64)
    start = _offsets(num_gt * num_pred)
    n = int((num_gt * num_pred).sum())
    fid = np.repeat(np.arange(len(frames)), num_gt * num_pred)  # (N,) frame of each pair
    local = np.arange(n) - start[fid]
    pi = _offsets(num_pred)[fid] + local // num_gt[fid]  # (N,) global lane indices of each pair
    gi = _offsets(num_gt)[fid] + local % num_gt[fid]
    dist = np.full(n, fill, dtype=np.float64)
    relax = np.maximum(0.5, 1.0 - 5e-3 * np.sqrt((gt**2).sum(-1)).min(axis=1))  # (nG,)
    cand = _chamfer_candidates(gt, pred, gi, pi, relax, mask_threshold)  # (Q,) pairs the mask may keep
    if len(cand):
        gi, pi = gi[cand], pi[cand]
        kg = gt.shape[1]
        d = _pair_point_distances(gt, pred, gi, pi)  # (Q, Kg, Kp)
        closed = (gt[gi, 0] == gt[gi, -1]).all(axis=-1)  # (Q,)
        # Minima over the short point axes as elementwise minima of slices (much faster than reduce).
        to_gt = _min_over(d, axis=1)  # (Q, Kp): each pred point to its nearest GT point
        if closed.any():
            to_gt[closed] = _min_over(d[closed, :-1], axis=1)
        to_pred = _min_over(d, axis=2)  # (Q, Kg): each GT point to its nearest pred point
        to_pred[closed, -1] = 0.0
        gt_sum = to_pred[:, 0].copy()  # summed in point order, as every earlier version
        for k in range(1, kg):
            gt_sum += to_pred[:, k]
        chamfer = (to_gt.mean(axis=1) + gt_sum / (kg - closed.astype(np.int64))) / 2  # (Q,)
        sel = np.flatnonzero(chamfer * relax[gi] < mask_threshold)
        if len(sel):
            # Frechet of (pred, gt) as the devkit's similaritymeasures call; the value is symmetric anyway.
            dist[cand[sel]] = discrete_frechet(d[sel].transpose(0, 2, 1)) * relax[gi[sel]]
    return _PairBatch(frames, num_gt, num_pred, start, dist)


def _chamfer_candidates(
    gt: np.ndarray, pred: np.ndarray, gi: np.ndarray, pi: np.ndarray, relax: np.ndarray, mask_threshold: float
) -> np.ndarray:
    """Positions of the pairs (gt[gi], pred[pi]) whose relaxed Chamfer distance may be below `mask_threshold`.

    Every point-to-point distance of a pair is at least the distance between the two lanes'
    axis-aligned bounding boxes, so the Chamfer distance (a mean of such distances) is too. A pair
    is dropped only when that bound, relaxed, clears the threshold by a relative 1e-9 (far above
    rounding); a NaN bound keeps the pair.
    """
    lo_g, hi_g = gt.min(axis=1), gt.max(axis=1)  # (nG, C)
    lo_p, hi_p = pred.min(axis=1), pred.max(axis=1)  # (nP, C)
    gap2 = np.zeros(len(gi))
    for c in range(gt.shape[-1]):
        gap = np.maximum(lo_g[gi, c] - hi_p[pi, c], lo_p[pi, c] - hi_g[gi, c])
        np.maximum(gap, 0.0, out=gap)
        gap2 += gap * gap
    bound = np.sqrt(gap2) * relax[gi]
    return np.flatnonzero(~(bound >= mask_threshold * (1.0 + 1e-9)))


def _pair_point_distances(gt: np.ndarray, pred: np.ndarray, gi: np.ndarray, pi: np.ndarray) -> np.ndarray:
    """(Q, Kg, Kp) Euclidean distances between the points of lanes gt[gi] and pred[pi].

    Squares summed coordinate by coordinate, then the square root: bit for bit what scipy's `cdist` gives.
    """
    acc = np.zeros((len(gi), gt.shape[1], pred.shape[1]))
    for c in range(gt.shape[-1]):
        diff = gt[gi, :, c][:, :, None] - pred[pi, :, c][:, None, :]
        np.multiply(diff, diff, out=diff)
        acc += diff
    return np.sqrt(acc, out=acc)


def _min_over(a: np.ndarray, axis: int) -> np.ndarray:
    """a.min(axis) for a short axis, as a running np.minimum over its slices (same values)."""
    a = np.moveaxis(a, axis, 0)
    out = a[0].copy()
    for k in range(1, len(a)):
        np.minimum(out, a[k], out=out)
    return out
