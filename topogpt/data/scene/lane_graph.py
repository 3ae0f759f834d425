"""LaneGraph: the one in-memory type for a scene's lane centerlines and their topology.

Frame and units (docs/design.md): ego frame, x forward, y left, metres. Lanes are float32 (M, K, 2),
every lane with the same K points ordered along the direction of travel; edges are int64 (E, 2)
rows (predecessor, successor): the end of lane `pred` continues into the start of lane `succ`.

Operations return new graphs and never modify their input. Counted skips (duplicate edges, lanes
dropped by a crop, ...) accumulate in `LaneGraph.skips`, so a pipeline can report them.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Sequence
from typing import Any, Literal

import numpy as np

from topogpt.data.scene.crop import crop_graph
from topogpt.data.scene.geometry import polyline_lengths, resample_lanes, resample_polylines

log = logging.getLogger(__name__)

#: Below this length (metres) a lane is degenerate: it has no direction.
MIN_LANE_LENGTH = 1e-3

#: Lane sort keys of `spatial_order`: the paper's [xmin, ymin, xmax, ymax], or the lanes' start points.
SortKey = Literal["extent", "start"]
SORT_KEYS: tuple[str, ...] = ("extent", "start")


class LaneGraph:
    """Lane centerlines (M, K, 2) plus directed successor edges (E, 2).

    Args:
        lanes: (M, K, 2) centerline points, ego frame, metres; K >= 2; cast to float32.
        edges: (E, 2) (predecessor, successor) lane indices; None for no edges.
        z: optional (M, K) heights, metres (OpenLane-V2 evaluation).
        ids: optional (M,) per-lane ids (int64), e.g. the source map's lanelet ids.
        scores: optional (M,) per-lane confidences in [0, 1] (predictions).
        name: where the graph comes from (file / scene id); every error message names it.
        skips: counts of things dropped while building the graph, by reason.

    Raises:
        ValueError: wrong shapes, non-finite values, zero-length lanes, edges to missing lanes.
        Self-loops and duplicate edges are dropped and counted in `skips` instead.
    """

    __slots__ = ("lanes", "edges", "z", "ids", "scores", "name", "skips")

    def __init__(
        self,
        lanes: np.ndarray,
        edges: np.ndarray | Sequence[Sequence[int]] | None = None,
        z: np.ndarray | None = None,
        ids: np.ndarray | None = None,
        scores: np.ndarray | None = None,
        *,
        name: str = "",
        skips: dict[str, int] | None = None,
    ) -> None:
        self.name = name
        self.skips = dict(skips or {})
        where = f"LaneGraph {name!r}" if name else "LaneGraph"
        lanes = np.asarray(lanes, dtype=np.float32)
        if lanes.ndim != 3 or lanes.shape[-1] != 2 or (lanes.shape[0] > 0 and lanes.shape[1] < 2):
            raise ValueError(f"{where}: field 'lanes' must be (M, K>=2, 2), got shape {lanes.shape}")
        m = lanes.shape[0]
        bad = ~np.isfinite(lanes).all(axis=(1, 2))
        if bad.any():
            raise ValueError(f"{where}: field 'lanes' has NaN/inf in lane(s) {np.flatnonzero(bad)[:10].tolist()}")
        if m:
            length = np.linalg.norm(np.diff(lanes, axis=1), axis=-1).sum(axis=1)
            short = length < MIN_LANE_LENGTH
            if short.any():
                raise ValueError(
                    f"{where}: field 'lanes' has zero-length lane(s) {np.flatnonzero(short)[:10].tolist()} "
                    f"(length < {MIN_LANE_LENGTH} m); build with LaneGraph.from_polylines to skip them"
                )
        self.lanes = lanes
        self.edges = self._check_edges(edges, m, where)
        self.z = self._check_per_point(z, "z", lanes.shape[:2], where)
        self.ids = None if ids is None else self._check_per_lane(np.asarray(ids, dtype=np.int64), "ids", m, where)
        self.scores = None
        if scores is not None:
            s = self._check_per_lane(np.asarray(scores, dtype=np.float32), "scores", m, where)
            if not np.isfinite(s).all():
                raise ValueError(f"{where}: field 'scores' has NaN/inf")
            self.scores = s

    # ------------------------------------------------------------------ validation helpers
    def _check_edges(self, edges: Any, m: int, where: str) -> np.ndarray:
        if edges is None:
            return np.zeros((0, 2), dtype=np.int64)
        e = np.asarray(edges)
        if e.size == 0:
            return np.zeros((0, 2), dtype=np.int64)
        if e.ndim != 2 or e.shape[1] != 2:
            raise ValueError(f"{where}: field 'edges' must be (E, 2), got shape {e.shape}")
        if not np.issubdtype(e.dtype, np.integer):
            if not np.isfinite(e).all() or (e != np.round(e)).any():
                raise ValueError(f"{where}: field 'edges' must hold integer lane indices")
        e = e.astype(np.int64)
        out_of_range = (e < 0) | (e >= m)
        if out_of_range.any():
            rows = np.flatnonzero(out_of_range.any(axis=1))
            raise ValueError(
                f"{where}: field 'edges' row(s) {rows[:10].tolist()} point to missing lanes "
                f"(e.g. {e[rows[0]].tolist()}, valid indices 0..{m - 1})"
            )
        loops = e[:, 0] == e[:, 1]
        if loops.any():
            self._count("self_loop_edges", int(loops.sum()))
            e = e[~loops]
        uniq, first = np.unique(e, axis=0, return_index=True)
        if len(uniq) < len(e):
            self._count("duplicate_edges", len(e) - len(uniq))
            e = e[np.sort(first)]
        return np.ascontiguousarray(e)

    @staticmethod
    def _check_per_point(a: Any, field: str, shape: tuple[int, ...], where: str) -> np.ndarray | None:
        if a is None:
            return None
        a = np.asarray(a, dtype=np.float32)
        if a.shape != shape:
            raise ValueError(f"{where}: field {field!r} must be {shape}, got {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"{where}: field {field!r} has NaN/inf")
        return a

    @staticmethod
    def _check_per_lane(a: np.ndarray, field: str, m: int, where: str) -> np.ndarray:
        if a.shape != (m,):
            raise ValueError(f"{where}: field {field!r} must be ({m},), got {a.shape}")
        return a

    def _count(self, reason: str, n: int) -> None:
        if n:
            self.skips[reason] = self.skips.get(reason, 0) + n
            log.debug("%s: dropped %d (%s)", self.name or "LaneGraph", n, reason)

    # ------------------------------------------------------------------ construction
    @classmethod
    def _raw(cls, lanes, edges, z=None, ids=None, scores=None, name="", skips=None) -> LaneGraph:
        """Build without validation: for operations whose output is valid by construction."""
        g = object.__new__(cls)
        g.lanes, g.edges, g.z, g.ids, g.scores = lanes, edges, z, ids, scores
        g.name, g.skips = name, dict(skips or {})
        return g

    @classmethod
    def empty(cls, k: int = 20, name: str = "") -> LaneGraph:
        """A scene without lanes."""
        return cls(np.zeros((0, k, 2), np.float32), name=name)

    @classmethod
    def from_polylines(
        cls,
        polylines: Iterable[np.ndarray],
        edges: np.ndarray | Sequence[Sequence[int]] | None = None,
        k: int = 20,
        *,
        ids: Sequence[int] | None = None,
        name: str = "",
    ) -> LaneGraph:
        """Build from polylines of any length, resampled to k points; bad polylines are skipped and counted.

        Skipped (with the reason in `skips`): fewer than 2 points (`short_polylines`), NaN/inf
        (`nonfinite_polylines`), zero length (`zero_length_lanes`). Edges touching a skipped lane are
        dropped (`edges_to_skipped_lanes`); edges to indices that never existed raise.

        Args:
            polylines: M arrays (K_i, 2) or (K_i, 3) (x, y[, z]).
            edges: (E, 2) indices into `polylines`.
            k: points per lane.
            ids: optional per-polyline ids.
            name: source name for messages.
        """
        polys = [np.asarray(p, dtype=np.float64) for p in polylines]
        where = f"LaneGraph {name!r}" if name else "LaneGraph"
        skips: dict[str, int] = {}
        keep = np.ones(len(polys), dtype=bool)
        has_z = bool(polys) and all(p.ndim == 2 and p.shape[1] == 3 for p in polys)
        for i, p in enumerate(polys):
            if p.ndim != 2 or p.shape[1] not in (2, 3):
                raise ValueError(f"{where}: polyline {i} must be (K, 2|3), got shape {p.shape}")
        counts = np.array([len(p) for p in polys], dtype=np.int64)
        finite = np.array([np.isfinite(p).all() for p in polys], dtype=bool)
        for reason, bad in (("short_polylines", counts < 2), ("nonfinite_polylines", ~finite & (counts >= 2))):
            if bad.any():
                skips[reason] = int(bad.sum())
            keep &= ~bad
        c = 3 if has_z else 2
        kept = [p[:, :c] for p, ok in zip(polys, keep, strict=False) if ok]
        idx = np.flatnonzero(keep)
        if kept:
            flat = np.concatenate(kept)
            offsets = np.concatenate([[0], np.cumsum([len(p) for p in kept])])
            ok = polyline_lengths(flat, offsets) >= MIN_LANE_LENGTH
            if (~ok).any():
                skips["zero_length_lanes"] = int((~ok).sum())
            res = resample_polylines(flat, offsets, k)[ok]
            idx = idx[ok]
        else:
            res = np.zeros((0, k, c))
        new_index = np.full(len(polys), -1, dtype=np.int64)
        new_index[idx] = np.arange(len(idx))
        e = np.zeros((0, 2), np.int64) if edges is None or len(edges) == 0 else np.asarray(edges, dtype=np.int64)
        if e.size:
            if e.ndim != 2 or e.shape[1] != 2:
                raise ValueError(f"{where}: field 'edges' must be (E, 2), got shape {e.shape}")
            if ((e < 0) | (e >= len(polys))).any():
                rows = np.flatnonzero(((e < 0) | (e >= len(polys))).any(axis=1))
                raise ValueError(f"{where}: field 'edges' row(s) {rows[:10].tolist()} point to missing lanes")
            e = new_index[e]
            gone = (e < 0).any(axis=1)
            if gone.any():
                skips["edges_to_skipped_lanes"] = int(gone.sum())
            e = e[~gone]
        lane_ids = None if ids is None else np.asarray(ids, dtype=np.int64)[idx]
        z = res[..., 2] if has_z else None
        return cls(res[..., :2], e, z=z, ids=lane_ids, name=name, skips=skips)

    # ------------------------------------------------------------------ basic properties
    @property
    def num_lanes(self) -> int:
        """M, the number of lanes."""
        return int(self.lanes.shape[0])

    @property
    def num_points(self) -> int:
        """K, points per lane."""
        return int(self.lanes.shape[1])

    def __len__(self) -> int:
        return self.num_lanes

    def __repr__(self) -> str:
        extra = f", skips={self.skips}" if self.skips else ""
        return f"LaneGraph(name={self.name!r}, M={self.num_lanes}, K={self.num_points}, E={len(self.edges)}{extra})"

    def replace(self, **changes: Any) -> LaneGraph:
        """A validated copy with some fields replaced (lanes, edges, z, ids, scores, name, skips)."""
        fields = {f: getattr(self, f) for f in self.__slots__}
        fields.update(changes)
        return LaneGraph(
            fields["lanes"],
            fields["edges"],
            z=fields["z"],
            ids=fields["ids"],
            scores=fields["scores"],
            name=fields["name"],
            skips=fields["skips"],
        )

    def _with(self, lanes: np.ndarray, z: np.ndarray | None = None) -> LaneGraph:
        """Same topology and per-lane fields, new geometry (no validation: callers keep it valid)."""
        return LaneGraph._raw(
            lanes, self.edges, self.z if z is None else z, self.ids, self.scores, self.name, self.skips
        )

    def adjacency(self) -> np.ndarray:
        """(M, M) bool matrix, A[i, j] = lane j succeeds lane i."""
        a = np.zeros((self.num_lanes, self.num_lanes), dtype=bool)
        a[self.edges[:, 0], self.edges[:, 1]] = True
        return a

    def lengths(self) -> np.ndarray:
        """(M,) polyline length of every lane, metres."""
        return np.linalg.norm(np.diff(self.lanes, axis=1), axis=-1).sum(axis=1)

    def distance_to_origin(self) -> np.ndarray:
        """(M,) smallest distance of any lane point to the ego origin, metres."""
        if self.num_lanes == 0:
            return np.zeros(0, np.float32)
        return np.linalg.norm(self.lanes, axis=-1).min(axis=1)

    # ------------------------------------------------------------------ geometry
    def transform(self, theta: float, translation: Sequence[float] = (0.0, 0.0)) -> LaneGraph:
        """Rotate by `theta` (radians, counter-clockwise) about the origin, then translate: p' = R p + t."""
        c, s = np.cos(theta), np.sin(theta)
        rot = np.array([[c, -s], [s, c]], dtype=np.float64)
        out = self.lanes.astype(np.float64) @ rot.T + np.asarray(translation, dtype=np.float64)
        return self._with(out.astype(np.float32))

    def inverse_transform(self, theta: float, translation: Sequence[float] = (0.0, 0.0)) -> LaneGraph:
        """Undo `transform(theta, translation)`: p = R^T (p' - t)."""
        c, s = np.cos(theta), np.sin(theta)
        rot = np.array([[c, -s], [s, c]], dtype=np.float64)
        out = (self.lanes.astype(np.float64) - np.asarray(translation, dtype=np.float64)) @ rot
        return self._with(out.astype(np.float32))

    def mirror(self) -> LaneGraph:
        """Mirror left-right (y -> -y).

        Point order, and so each lane's direction of travel and every edge, is unchanged: a lane that
        ran forward still runs forward, now on the other side. (Right-hand traffic becomes left-hand
        traffic, which is the point of the augmentation.)
        """
        out = self.lanes.copy()
        out[..., 1] *= -1.0
        return self._with(out)

    def resample(self, k: int) -> LaneGraph:
        """Every lane resampled to k points uniformly in arc length (z interpolated alike)."""
        if k == self.num_points:
            return self
        if self.num_lanes == 0:
            z = None if self.z is None else np.zeros((0, k), np.float32)  # an empty graph keeps having z
            return LaneGraph._raw(np.zeros((0, k, 2), np.float32), self.edges, z, self.ids, self.scores, self.name)
        pts = self.lanes if self.z is None else np.concatenate([self.lanes, self.z[..., None]], axis=-1)
        res = resample_lanes(pts.astype(np.float64), k).astype(np.float32)
        return LaneGraph._raw(
            np.ascontiguousarray(res[..., :2]),
            self.edges,
            None if self.z is None else np.ascontiguousarray(res[..., 2]),
            self.ids,
            self.scores,
            self.name,
            self.skips,
        )

    def subset(self, keep: np.ndarray) -> LaneGraph:
        """Keep the lanes selected by a bool mask or index array, in that order; edges remapped."""
        keep = np.asarray(keep)
        idx = np.flatnonzero(keep) if keep.dtype == bool else keep.astype(np.int64)
        new_index = np.full(self.num_lanes, -1, dtype=np.int64)
        new_index[idx] = np.arange(len(idx))
        e = new_index[self.edges] if len(self.edges) else self.edges
        e = e[(e >= 0).all(axis=1)] if len(e) else e
        return LaneGraph._raw(
            self.lanes[idx],
            np.ascontiguousarray(e),
            None if self.z is None else self.z[idx],
            None if self.ids is None else self.ids[idx],
            None if self.scores is None else self.scores[idx],
            self.name,
            self.skips,
        )

    def sort(self, tol: float = 0.5, key: SortKey = "extent") -> tuple[LaneGraph, np.ndarray]:
        """Spatial lexicographic sort, on [xmin, ymin, xmax, ymax] (ScenarioDreamer / TopoGPT) by default.

        Each key is bucketed to `tol` metres (floor(v / tol)) so that sub-`tol` noise does not flip
        the order of lanes whose keys are nearly equal; ties are broken by the exact keys and then by
        the start, middle and end points, so the result does not depend on the input order.
        `key="start"` sorts on [start x, start y, end x, end y] instead (see `spatial_order`).

        Returns:
            (sorted graph, perm) with perm (M,) int64: new lane i is old lane perm[i].
        """
        if self.num_lanes <= 1:
            return self, np.arange(self.num_lanes, dtype=np.int64)
        perm = spatial_order(self.lanes, tol, key=key)
        return self.subset(perm), perm

    def crop(
        self,
        x_range: tuple[float, float],
        y_range: tuple[float, float],
        k: int | None = None,
        min_length: float = 0.25,
    ) -> LaneGraph:
        """Cut the graph to the box x_range x y_range (closed).

        A lane crossing the border is cut at the crossing; a lane that leaves and re-enters becomes
        several lanes (pieces keep the lane's id and score); pieces are resampled to k points (default:
        the graph's K). Lanes entirely inside are kept as they are. An edge survives only when the
        predecessor's end and the successor's start both stay inside. Pieces shorter than `min_length`
        metres are dropped and counted in `skips['cropped_short_pieces']`.
        """
        k = self.num_points if k is None else k
        return crop_graph(self, x_range, y_range, k, max(min_length, MIN_LANE_LENGTH))

    # ------------------------------------------------------------------ batches of scenes
    @staticmethod
    def union(graphs: Sequence[LaneGraph]) -> LaneGraph:
        """Disjoint union of scenes with the same K, for batched processing.

        Per-lane operations (transforms, crop, subset, tokenising, rasterising) on the union equal
        the same operations on each scene. The union's `ids` hold each lane's scene index (0..B-1),
        which crop and subset carry along; `split` undoes the union. Per-lane ids and scores of the
        inputs are not kept.
        """
        if not graphs:
            return LaneGraph._raw(
                np.zeros((0, 20, 2), np.float32), np.zeros((0, 2), np.int64), ids=np.zeros(0, np.int64)
            )
        k = graphs[0].num_points
        if any(g.num_points != k for g in graphs):
            raise ValueError(f"LaneGraph.union: scenes have different K {sorted({g.num_points for g in graphs})}")
        counts = np.array([g.num_lanes for g in graphs], dtype=np.int64)
        start = np.cumsum(counts) - counts
        edges = [g.edges + o for g, o in zip(graphs, start, strict=False) if len(g.edges)]
        z = np.concatenate([g.z for g in graphs]) if all(g.z is not None for g in graphs) else None
        return LaneGraph._raw(
            np.concatenate([g.lanes for g in graphs]),
            np.concatenate(edges) if edges else np.zeros((0, 2), np.int64),
            z,
            np.repeat(np.arange(len(graphs), dtype=np.int64), counts),
            name="union",
        )

    def split(self, n: int, names: Sequence[str] | None = None) -> list[LaneGraph]:
        """Undo `union`: n scenes from a union whose `ids` are scene indices in ascending order."""
        scene = self.ids if self.ids is not None else np.zeros(self.num_lanes, np.int64)
        bounds = np.searchsorted(scene, np.arange(n + 1))
        e_scene = scene[self.edges[:, 0]] if len(self.edges) else np.zeros(0, np.int64)
        e_order = np.argsort(e_scene, kind="stable")
        edges, e_scene = self.edges[e_order], e_scene[e_order]
        e_bounds = np.searchsorted(e_scene, np.arange(n + 1))
        out = []
        for i in range(n):
            lo, hi = bounds[i], bounds[i + 1]
            out.append(
                LaneGraph._raw(
                    self.lanes[lo:hi],
                    edges[e_bounds[i] : e_bounds[i + 1]] - lo,
                    None if self.z is None else self.z[lo:hi],
                    None,
                    None if self.scores is None else self.scores[lo:hi],
                    names[i] if names is not None else "",
                )
            )
        return out

    # ------------------------------------------------------------------ comparison / serialisation
    def allclose(self, other: LaneGraph, atol: float = 1e-5) -> bool:
        """Same geometry (to atol) and the same edge set."""
        if self.lanes.shape != other.lanes.shape or not np.allclose(self.lanes, other.lanes, atol=atol):
            return False
        return set(map(tuple, self.edges.tolist())) == set(map(tuple, other.edges.tolist()))

    def to_dict(self) -> dict[str, Any]:
        """Plain arrays (for shards / JSON); `from_dict` inverts it."""
        d: dict[str, Any] = {"lanes": self.lanes, "edges": self.edges, "name": self.name}
        for f in ("z", "ids", "scores"):
            if getattr(self, f) is not None:
                d[f] = getattr(self, f)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> LaneGraph:
        """Inverse of `to_dict`; validates."""
        return cls(
            d["lanes"], d.get("edges"), z=d.get("z"), ids=d.get("ids"), scores=d.get("scores"), name=d.get("name", "")
        )


def spatial_order(
    lanes: np.ndarray, tol: float = 0.5, group: np.ndarray | None = None, key: SortKey = "extent"
) -> np.ndarray:
    """Permutation sorting lanes on bucketed keys (see `LaneGraph.sort`).

    Args:
        lanes: (M, K, 2) lanes.
        tol: key bucket size, metres (0: exact keys).
        group: optional (M,) scene index, the primary key, so a union of scenes sorts scene by scene.
        key: "extent", the paper's [xmin, ymin, xmax, ymax] over all points; or "start",
            [start x, start y, end x, end y], so that lanes come in the order their first points
            sweep the scene (a lane running towards -x is placed by where it starts, not by its far end).

    Returns:
        (M,) int64 permutation.
    """
    if key not in SORT_KEYS:
        raise ValueError(f"spatial_order: key must be one of {SORT_KEYS}, got {key!r}")
    m, k = lanes.shape[:2]
    if m == 0:
        return np.zeros(0, np.int64)
    lo, hi = (lanes[:, 0], lanes[:, -1]) if key == "start" else (lanes.min(axis=1), lanes.max(axis=1))  # (M, 2) each
    keys = np.stack([lo[:, 0], lo[:, 1], hi[:, 0], hi[:, 1]]).astype(np.float64)  # (4, M)
    bucketed = np.floor(keys / tol) if tol > 0 else keys
    tiebreak = lanes[:, [0, k // 2, -1]].reshape(m, -1).T  # (6, M) start, middle, end
    # np.lexsort sorts by the last key first.
    stack = [tiebreak[::-1], keys[::-1], bucketed[::-1]]
    if group is not None:
        stack.append(np.asarray(group)[None])
    return np.lexsort(np.concatenate(stack, axis=0)).astype(np.int64)
