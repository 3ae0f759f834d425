"""GlobalMap: the one map-level type every reader returns (before scenes are cut).

A GlobalMap holds a whole HD map in the source's own metric frame (right-handed, metres):
lane centerline polylines with ids, directed successor edges, and, where the source has them,
left/right boundaries with their mark types, an intersection flag and ego poses from logs.

Readers build it with `GlobalMap.build`, which resolves successor *ids* to lane *indices* and
counts (never silently drops) every bad item: lanes under 2 points, NaN coordinates, successor ids
that point to no lane, duplicate successor entries. The counts end up in `GlobalMap.skips` and from
there in the `stats.json` of a prepared dataset.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

#: Mark type written when a source has no (or an unknown) boundary mark type.
UNKNOWN_MARK = "unknown"


def _count(skips: dict[str, int], reason: str, n: int = 1) -> None:
    if n:
        skips[reason] = skips.get(reason, 0) + int(n)


@dataclass
class GlobalMap:
    """A whole map: N lanes, E successor edges, optional boundaries and ego poses.

    Attributes:
        name: map name (e.g. 'carla_Town03', an AV2 log id); splits are made by this name.
        source: reader name ('lanelet2', 'av2', 'nuplan', 'waymo').
        lanes: N centerline polylines, each (K_i >= 2, 2) float64, ordered along the travel direction.
        ids: (N,) int64 source ids of the lanes.
        edges: (E, 2) int64 (predecessor index, successor index) into `lanes`, unique, no self-loops
            unless a lane is a closed ring (see `rings`).
        left: optional N left boundaries (L_i, 2) float64 (left of the travel direction).
        right: optional N right boundaries.
        left_marks / right_marks: optional N mark-type strings of the boundaries.
        is_intersection: optional (N,) bool.
        rings: (N,) bool, lane is a closed loop (start == end) made by merging a cycle.
        poses: optional (P, 3) float64 ego poses (x, y, heading) from the source's logs.
        pose_logs: optional P log names of the poses (splits by log).
        skips: counts of dropped items by reason.
    """

    name: str
    source: str
    lanes: list[np.ndarray]
    ids: np.ndarray
    edges: np.ndarray
    left: list[np.ndarray] | None = None
    right: list[np.ndarray] | None = None
    left_marks: list[str] | None = None
    right_marks: list[str] | None = None
    is_intersection: np.ndarray | None = None
    rings: np.ndarray | None = None
    poses: np.ndarray | None = None
    pose_logs: list[str] | None = None
    skips: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = len(self.lanes)
        self.ids = np.asarray(self.ids, dtype=np.int64).reshape(n)
        self.edges = np.asarray(self.edges, dtype=np.int64).reshape(-1, 2)
        if self.rings is None:
            self.rings = np.zeros(n, dtype=bool)
        if len(self.edges) and ((self.edges < 0) | (self.edges >= n)).any():
            raise ValueError(f"GlobalMap {self.name!r}: field 'edges' points to missing lanes")
        for f in ("left", "right", "left_marks", "right_marks"):
            v = getattr(self, f)
            if v is not None and len(v) != n:
                raise ValueError(f"GlobalMap {self.name!r}: field {f!r} has {len(v)} entries for {n} lanes")

    # ------------------------------------------------------------------ properties
    @property
    def num_lanes(self) -> int:
        return len(self.lanes)

    @property
    def has_boundaries(self) -> bool:
        return self.left is not None and self.right is not None

    def in_degree(self) -> np.ndarray:
        """(N,) number of predecessors of each lane."""
        return (
            np.bincount(self.edges[:, 1], minlength=self.num_lanes)
            if len(self.edges)
            else np.zeros(self.num_lanes, np.int64)
        )

    def out_degree(self) -> np.ndarray:
        """(N,) number of successors of each lane."""
        return (
            np.bincount(self.edges[:, 0], minlength=self.num_lanes)
            if len(self.edges)
            else np.zeros(self.num_lanes, np.int64)
        )

    def lengths(self) -> np.ndarray:
        """(N,) centerline lengths, metres."""
        if not self.lanes:
            return np.zeros(0)
        flat, offsets = self.flat()
        seg = np.linalg.norm(np.diff(flat, axis=0), axis=-1)
        seg[offsets[1:-1] - 1] = 0.0
        return np.add.reduceat(np.append(seg, 0.0), offsets[:-1])

    def flat(self) -> tuple[np.ndarray, np.ndarray]:
        """All centerline points (sum K_i, 2) and offsets (N + 1,)."""
        counts = np.array([len(p) for p in self.lanes], dtype=np.int64)
        offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        flat = np.concatenate(self.lanes) if self.lanes else np.zeros((0, 2))
        return flat, offsets

    def count_forks_merges(self) -> tuple[int, int]:
        """(forks, merges): lanes with more than one successor / more than one predecessor."""
        return int((self.out_degree() > 1).sum()), int((self.in_degree() > 1).sum())

    def summary(self) -> dict[str, Any]:
        forks, merges = self.count_forks_merges()
        return {
            "name": self.name,
            "source": self.source,
            "lanes": self.num_lanes,
            "edges": int(len(self.edges)),
            "forks": forks,
            "merges": merges,
            "rings": int(self.rings.sum()),
            "length_m": float(self.lengths().sum()),
            "poses": 0 if self.poses is None else int(len(self.poses)),
            "skips": dict(self.skips),
        }

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_columns(
        cls, name: str, source: str, cols: Mapping[str, Any], skips: dict[str, int], where: str
    ) -> GlobalMap:
        """`build` from a boundary-map reader's columns (Lanelet2, nuPlan): `ids`, `centers`, `succ`, `lefts`,
        `rights`, `lmarks`, `rmarks`, `inter`."""
        return cls.build(
            name, source, cols["ids"], cols["centers"], cols["succ"], left=cols["lefts"], right=cols["rights"],
            left_marks=cols["lmarks"], right_marks=cols["rmarks"], is_intersection=cols["inter"], skips=skips,
            where=where,
        )  # fmt: skip

    @classmethod
    def build(
        cls,
        name: str,
        source: str,
        ids: Sequence[int],
        centerlines: Sequence[np.ndarray],
        successors: Mapping[int, Sequence[int]] | Sequence[Sequence[int]],
        *,
        predecessors: Mapping[int, Sequence[int]] | Sequence[Sequence[int]] | None = None,
        left: Sequence[np.ndarray] | None = None,
        right: Sequence[np.ndarray] | None = None,
        left_marks: Sequence[str] | None = None,
        right_marks: Sequence[str] | None = None,
        is_intersection: Sequence[bool] | None = None,
        poses: np.ndarray | None = None,
        pose_logs: Sequence[str] | None = None,
        skips: dict[str, int] | None = None,
        where: str = "",
    ) -> GlobalMap:
        """Validate raw reader output and resolve successor ids to indices.

        Args:
            ids: N lane ids (unique; a repeated id raises).
            centerlines: N polylines (K_i, >=2) (only x, y are kept).
            successors: successor ids per lane, either a mapping id -> ids or a list aligned with `ids`.
            predecessors: optional, the same for predecessors; they add edges (pred -> lane), so a source
                listing a link only on one side still yields it.
            where: the file name used in error messages.

        Lanes with fewer than 2 points (`short_polylines`) or non-finite points (`nonfinite_polylines`)
        are dropped; successor ids naming no (kept) lane are counted as `dangling_successors`;
        repeated successor entries as `duplicate_successors`.
        """
        where = where or name
        skips = dict(skips or {})
        ids = [int(i) for i in ids]
        _check_ids(ids, centerlines, where)
        keep, polys, dropped = _keep_lanes(ids, centerlines, successors, skips, where)
        e = _resolve_edges(ids, keep, dropped, successors, predecessors, skips, where)

        def pick(x, fn=lambda v: v):
            return None if x is None else [fn(x[i]) for i in keep]

        def bound(b):
            b = np.asarray(b, dtype=np.float64)
            return np.ascontiguousarray(b[:, :2]) if b.ndim == 2 and len(b) else np.zeros((0, 2))

        return cls(
            name=name,
            source=source,
            lanes=polys,
            ids=np.array([ids[i] for i in keep], dtype=np.int64),
            edges=e,
            left=pick(left, bound),
            right=pick(right, bound),
            left_marks=pick(left_marks, str),
            right_marks=pick(right_marks, str),
            is_intersection=None if is_intersection is None else np.array([bool(is_intersection[i]) for i in keep]),
            poses=None if poses is None else np.asarray(poses, dtype=np.float64).reshape(-1, 3),
            pose_logs=None if pose_logs is None else list(pose_logs),
            skips=skips,
        )


def _per_lane(x, ids: list[int], i: int):
    """Lane i's entry of `x`: a mapping id -> value or a list aligned with `ids`."""
    return x.get(ids[i], ()) if isinstance(x, Mapping) else x[i]


def _check_ids(ids: list[int], centerlines: Sequence[np.ndarray], where: str) -> None:
    """Raise on a repeated lane id, or a centerline count other than the id count."""
    if len(set(ids)) != len(ids):
        seen: set[int] = set()
        dup = next(i for i in ids if i in seen or seen.add(i))  # type: ignore[func-returns-value]
        raise ValueError(f"{where}: lane id {dup} appears more than once")
    if len(centerlines) != len(ids):
        raise ValueError(f"{where}: {len(centerlines)} centerlines for {len(ids)} lane ids")


def _keep_lanes(
    ids: list[int], centerlines: Sequence[np.ndarray], successors, skips: dict[str, int], where: str
) -> tuple[list[int], list[np.ndarray], dict[int, list[int]]]:
    """(indices of the lanes kept, their (K, 2) polylines, dropped lane id -> its successor ids); drops counted."""
    keep = []
    polys = []
    dropped: dict[int, list[int]] = {}  # id of a dropped lane -> its successor ids (bridged over)
    for i, p in enumerate(centerlines):
        p = np.asarray(p, dtype=np.float64)
        if p.ndim != 2 or p.shape[-1] < 2:
            raise ValueError(f"{where}: lane {ids[i]}: centerline must be (K, 2|3), got shape {p.shape}")
        p = p[:, :2]
        reason = None
        if len(p) < 2:
            reason = "short_polylines"
        elif not np.isfinite(p).all():
            reason = "nonfinite_polylines"
        elif np.linalg.norm(np.diff(p, axis=0), axis=-1).sum() < 1e-3:
            reason = "zero_length_lanes"
        if reason is not None:
            _count(skips, reason)
            log.warning("%s: lane %d skipped (%s, %d point(s))", where, ids[i], reason, len(p))
            dropped[ids[i]] = [int(s) for s in _per_lane(successors, ids, i)]
            continue
        keep.append(i)
        polys.append(np.ascontiguousarray(p))
    return keep, polys, dropped


def _resolve_edges(
    ids: list[int],
    keep: list[int],
    dropped: dict[int, list[int]],
    successors,
    predecessors,
    skips: dict[str, int],
    where: str,
) -> np.ndarray:
    """(E, 2) unique (predecessor, successor) indices into the kept lanes; bad links counted."""
    index = {ids[i]: j for j, i in enumerate(keep)}

    def resolve(sid: int) -> list[int]:
        # A successor that was dropped (degenerate) is bridged: its own successors are used instead.
        out, todo, seen = [], [sid], set()
        while todo:
            s = todo.pop()
            if s in seen:
                continue
            seen.add(s)
            if s in index:
                out.append(index[s])
            elif s in dropped:
                _count(skips, "bridged_dropped_lanes")
                todo.extend(dropped[s])
            else:
                _count(skips, "dangling_successors")
                log.debug("%s: successor id %s names no lane", where, s)
        return out

    pairs: list[tuple[int, int]] = []
    for j, i in enumerate(keep):
        for s in _per_lane(successors, ids, i):
            pairs.extend((j, t) for t in resolve(int(s)))
        if predecessors is not None:
            for s in _per_lane(predecessors, ids, i):
                t = index.get(int(s))
                if t is None:
                    _count(skips, "dangling_predecessors")
                else:
                    pairs.append((t, j))
    e = np.array(pairs, dtype=np.int64).reshape(-1, 2)
    if len(e):
        loops = e[:, 0] == e[:, 1]
        _count(skips, "self_loop_successors", int(loops.sum()))
        e = e[~loops]
        uniq, first = np.unique(e, axis=0, return_index=True)
        if predecessors is None:
            _count(skips, "duplicate_successors", len(e) - len(uniq))
        e = e[np.sort(first)]
    return e
