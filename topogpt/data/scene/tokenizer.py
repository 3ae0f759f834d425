"""Bezier lane tokenizer (TopoGPT section 3.2): LaneGraph <-> token ids.

Grammar: ``<SOS> <SEP> t0 t1 t2 t3 <SEP> t0 t1 t2 t3 ... <EOS>`` then PAD, 5 tokens per lane.
Each lane is a cubic Bezier with c0 = first point, c3 = last point and c1, c2 from a least-squares
fit (`topogpt.data.scene.geometry.fit_bezier`); every control point is quantised on the point grid of the
tokenizer's `BEVGrid` (`topogpt.data.scene.bev`: the paper's Q(v, vmax), bins, token ids and special ids).

`point_param="on_curve"` (our option, not the paper's) quantises the curve's own points at t = 0, 1/3,
2/3, 1 instead of its control points: the same endpoints, but the two inner tokens lie on the lane
(where the raster draws it) rather than off it on a bend. Decoding recovers the control points exactly
from the four points (the cubic through them, `ON_CURVE_TO_CONTROL`).

`point_order="ends_first"` (our option, not the paper's) emits a lane's four points as p0, p3, p1, p2: its
start, then its end, then the two inner points. The sequence fixes where a lane ends before its shape, so
the inner points are conditioned on both endpoints; in the paper's order p0..p3 the lane's extent is
implicit in p1 (about a third along it) before the end is ever named. The grammar, the vocabulary and the
decoded lanes are the same; `token_to_control` folds the order into the decoding.

Decoding puts each control point at the centre of its bin (`BEVGrid.dequantize`), so the per-axis error
is at most half a bin width vmax / (N_bins - 1) / 2. Endpoints shared by connected lanes are the same point,
so they quantise to the same token and decode to the same point; edges are recovered by the endpoint rule
(end(i) within `endpoint_eps` of start(j)).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from topogpt.data.scene.bev import LANE_TOKENS, NUM_SPECIAL, PAPER_BEV, POINT_ORDERS, BEVGrid, SpecialToken, max_length
from topogpt.data.scene.geometry import bernstein, evaluate_bezier, fit_bezier
from topogpt.data.scene.lane_graph import MIN_LANE_LENGTH, SORT_KEYS, LaneGraph, SortKey, spatial_order

log = logging.getLogger(__name__)


#: What a lane's four point tokens quantise: its Bezier control points (the paper) or its points at t = 0, 1/3,
#: 2/3, 1 (`LaneTokenizer.point_param`).
PointParam = Literal["control", "on_curve"]
POINT_PARAMS: tuple[str, ...] = ("control", "on_curve")

#: Order of a lane's four point tokens (`LaneTokenizer.point_order`, slots in `topogpt.data.scene.bev.POINT_ORDERS`).
PointOrder = Literal["paper", "ends_first"]

#: (4, 4) control points -> curve points at t = 0, 1/3, 2/3, 1 (rows: the Bernstein basis at those t) ...
CONTROL_TO_ON_CURVE = bernstein(np.array([0.0, 1.0, 2.0, 3.0]) / 3.0)
#: ... and back: c1 = (-5 p0 + 18 p1 - 9 p2 + 2 p3) / 6, c2 = (2 p0 - 9 p1 + 18 p2 - 5 p3) / 6.
ON_CURVE_TO_CONTROL = np.linalg.inv(CONTROL_TO_ON_CURVE)


class TokenizerError(ValueError):
    """A token sequence that does not follow the grammar."""


@dataclass
class TokenizedScene:
    """What `LaneTokenizer.encode_with_info` returns besides the ids."""

    ids: np.ndarray
    """(T,) int64 token ids, T = 2 + 5 * M_kept."""
    order: np.ndarray
    """(M_kept,) index into the input graph of the lane encoded at each position."""
    dropped_lanes: int = 0
    """Lanes beyond `max_lanes`, farthest from the ego first."""
    clipped_points: int = 0
    """Point-token coordinates clipped into the range (inner control points may leave it; on-curve points lie on
    the fitted curve, near the lane)."""
    collapsed_lanes: int = 0
    """Lanes shorter than a bin whose four control points all fall into one cell: no length left to
    encode, so they are left out (and counted) rather than decoded as zero-length lanes."""
    control_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 2)))
    """(M_kept, 4, 2) continuous control points before quantisation (sorted order)."""


@dataclass(frozen=True)
class TokenizerConfig:
    """The `LaneTokenizer` options besides its BEV grid, as a run's configs give them (`data.init_args.tokenizer`,
    linked to the model; a YAML fragment file may hold them). Fields as `LaneTokenizer`'s keywords."""

    max_lanes: int = 120
    endpoint_eps: float = 0.5
    k: int = 20
    sort_tol: float = 0.5
    sort_key: SortKey = "extent"
    point_param: PointParam = "control"
    point_order: PointOrder = "paper"

    @classmethod
    def coerce(cls, value: TokenizerConfig | dict | None) -> TokenizerConfig:
        """A config from itself, a dict of its fields (`LaneTokenizer.options()`, a checkpoint's) or None."""
        return value if isinstance(value, cls) else cls(**(value or {}))

    def build(self, bev: BEVGrid) -> LaneTokenizer:
        """The tokenizer of these options on `bev`."""
        return LaneTokenizer(bev, **self.__dict__)


class LaneTokenizer:
    """Bezier lane tokenizer.

    Args:
        bev: the BEV box and its point grid (bins per axis), `topogpt.data.scene.bev.BEVGrid`.
        max_lanes: lane cap; beyond it the lanes farthest from the ego are dropped and counted.
        endpoint_eps: decoding topology rule, metres: j succeeds i when |end(i) - start(j)| <= eps.
        k: points per decoded lane.
        sort_tol: tie tolerance of the spatial sort, metres.
        sort_key: lane order of the sequence (`spatial_order`): "extent", the paper's
            [xmin, ymin, xmax, ymax]; or "start", [start x, start y, end x, end y], so that every lane's
            first token comes where the sweep is (our option, not the paper's; measured in docs/results.md).
        point_param: what the four point tokens quantise: "control", the Bezier control points (paper), or
            "on_curve", the curve's points at t = 0, 1/3, 2/3, 1 (our option; see the module docstring).
        point_order: the order of a lane's four point tokens: "paper" (p0 p1 p2 p3) or "ends_first"
            (p0 p3 p1 p2: start, end, then the inner points; our option, see the module docstring).
    """

    pad_id = int(SpecialToken.PAD)
    sos_id = int(SpecialToken.SOS)
    sep_id = int(SpecialToken.SEP)
    eos_id = int(SpecialToken.EOS)

    def __init__(
        self,
        bev: BEVGrid = PAPER_BEV,
        max_lanes: int = 120,
        endpoint_eps: float = 0.5,
        k: int = 20,
        sort_tol: float = 0.5,
        sort_key: SortKey = "extent",
        point_param: PointParam = "control",
        point_order: PointOrder = "paper",
    ) -> None:
        if not isinstance(bev, BEVGrid):
            raise TypeError(f"LaneTokenizer: bev must be a topogpt.data.scene.bev.BEVGrid, got {type(bev).__name__}")
        self.bev = bev
        if max_lanes < 1 or k < 2:
            raise ValueError(f"LaneTokenizer: max_lanes >= 1 and k >= 2 required, got {max_lanes}, {k}")
        if sort_key not in SORT_KEYS:
            raise ValueError(f"LaneTokenizer: field 'sort_key' must be one of {SORT_KEYS}, got {sort_key!r}")
        self.sort_key = sort_key
        if point_param not in POINT_PARAMS:
            raise ValueError(f"LaneTokenizer: field 'point_param' must be one of {POINT_PARAMS}, got {point_param!r}")
        self.point_param = point_param
        if point_order not in POINT_ORDERS:
            raise ValueError(
                f"LaneTokenizer: field 'point_order' must be one of {tuple(POINT_ORDERS)}, got {point_order!r}"
            )
        self.point_order = point_order
        slots = POINT_ORDERS[point_order]
        self.end_slot = slots.index(3)
        """Index among a lane's four point tokens of its end point (3 in the paper's order); the start is 0."""
        points_to_tokens = np.eye(4)[list(slots)]  # (4, 4): token j = point slots[j]
        control_to_points = np.eye(4) if point_param == "control" else CONTROL_TO_ON_CURVE
        self.control_to_token = points_to_tokens @ control_to_points
        """(4, 4) matrix: the four token points (in sequence order) = control_to_token @ the control points."""
        self.token_to_control = np.linalg.inv(self.control_to_token)
        """(4, 4) matrix: control points = token_to_control @ the four decoded token points."""
        self._identity = point_param == "control" and point_order == "paper"
        self.max_lanes, self.endpoint_eps, self.k = int(max_lanes), float(endpoint_eps), int(k)
        self.sort_tol = float(sort_tol)

    # ------------------------------------------------------------------ vocabulary
    @property
    def vocab_size(self) -> int:
        """Special tokens plus one token per point cell of the BEV grid."""
        return self.bev.vocab_size

    @property
    def max_length(self) -> int:
        """Longest sequence: SOS + 5 * max_lanes + EOS."""
        return max_length(self.max_lanes)

    def options(self) -> dict:
        """The constructor's keywords besides `bev` (with the BEV grid: all a checkpoint and its data must share)."""
        return {
            "max_lanes": self.max_lanes,
            "endpoint_eps": self.endpoint_eps,
            "k": self.k,
            "sort_tol": self.sort_tol,
            "sort_key": self.sort_key,
            "point_param": self.point_param,
            "point_order": self.point_order,
        }

    def tokens_to_control(self, tokens: np.ndarray) -> np.ndarray:
        """(..., 4) point-token ids of lanes, in sequence order -> (..., 4, 2) Bezier control points, metres."""
        pts = self.bev.tokens_to_points(tokens)  # (..., 4, 2) bin centres of the four token points
        return pts if self._identity else np.einsum("ij,...jc->...ic", self.token_to_control, pts)

    # ------------------------------------------------------------------ encode
    def encode(self, graph: LaneGraph) -> np.ndarray:
        """LaneGraph -> (T,) int64 ids, T = 2 + 5 * (lanes kept)."""
        return self.encode_with_info(graph).ids

    def encode_with_info(self, graph: LaneGraph) -> TokenizedScene:
        """Encode and report what was dropped or clipped (see `TokenizedScene`)."""
        scene = np.zeros(graph.num_lanes, np.int64)
        ids, lengths, order, stats, ctrl = self._encode_lanes(graph.lanes, scene, 1, None)
        dropped, clipped, collapsed = (int(v[0]) for v in stats)
        if dropped:
            log.debug("%s: %d lanes over the cap of %d dropped", graph.name or "scene", dropped, self.max_lanes)
        return TokenizedScene(ids[0, : lengths[0]], order, dropped, clipped, collapsed, ctrl)

    def encode_batch(self, graphs: Sequence[LaneGraph], max_length: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Encode B scenes at once (one Bezier solve, one sort) and right-pad with PAD.

        Args:
            graphs: B scenes.
            max_length: pad to this length (default: the longest sequence in the batch).

        Returns:
            ids (B, T) int64 and mask (B, T) bool (True on real tokens).
        """
        return self.encode_union(LaneGraph.union(graphs), len(graphs), max_length)[:2]

    def encode_union(
        self, union: LaneGraph, n: int, max_length: int | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Encode a `LaneGraph.union` of n scenes (its `ids` are scene indices).

        Returns:
            ids (n, T) int64, mask (n, T) bool, and (3, n) int64 per-scene counts of lanes dropped
            over the cap, clipped control-point coordinates and collapsed lanes.
        """
        scene = union.ids if union.ids is not None else np.zeros(union.num_lanes, np.int64)
        ids, lengths, _, stats, _ = self._encode_lanes(union.lanes, scene, n, max_length)
        mask = np.arange(ids.shape[1])[None, :] < lengths[:, None]
        return ids, mask, stats

    def _encode_lanes(
        self, lanes: np.ndarray, scene: np.ndarray, n: int, max_length: int | None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Core of every encode: lanes (M, K, 2) of n scenes (scene (M,) ascending) -> padded ids.

        Returns:
            ids (n, T), lengths (n,), order (M_kept,) lane indices in sequence order,
            stats (3, n) [dropped, clipped, collapsed], control points (M_kept, 4, 2).
        """
        m = len(lanes)
        counts = np.bincount(scene, minlength=n)
        first = np.cumsum(counts) - counts  # (n,) first lane of each scene
        idx = np.arange(m)
        if (counts > self.max_lanes).any():
            # Farthest lanes from the ego are dropped first; stable on ties.
            dist = np.hypot(lanes[..., 0], lanes[..., 1]).min(axis=1)
            by_dist = np.lexsort((dist, scene))
            rank = np.empty(m, np.int64)
            rank[by_dist] = np.arange(m) - first[scene[by_dist]]
            idx = idx[rank < self.max_lanes]
        dropped = counts - np.bincount(scene[idx], minlength=n)
        idx = idx[spatial_order(lanes[idx], self.sort_tol, group=scene[idx], key=self.sort_key)]
        ctrl = fit_bezier(lanes[idx]) if len(idx) else np.zeros((0, 4, 2))
        # Endpoints are the lanes' own points: connected lanes share them exactly.
        ctrl[:, 0], ctrl[:, 3] = lanes[idx, 0], lanes[idx, -1]
        pts = ctrl if self._identity else np.einsum("ij,mjc->mic", self.control_to_token, ctrl)
        q, outside = self.bev.quantize(pts)  # (M', 4, 2) bins, clipped coordinates
        out_of_range = outside.sum(axis=(1, 2))  # (M',)
        tok = self.bev.bins_to_tokens(q)  # (M', 4)
        clipped = np.bincount(scene[idx], weights=out_of_range, minlength=n).astype(np.int64)
        collapsed = (tok == tok[:, :1]).all(axis=1)
        n_collapsed = np.bincount(scene[idx][collapsed], minlength=n)
        keep = ~collapsed
        idx, ctrl, tok = idx[keep], ctrl[keep], tok[keep]
        s = scene[idx]
        per = np.bincount(s, minlength=n)
        lengths = 2 + LANE_TOKENS * per
        t = int(lengths.max(initial=2)) if max_length is None else int(max_length)
        if lengths.max(initial=2) > t:
            raise ValueError(f"encode: a sequence of {lengths.max()} tokens exceeds max_length={t}")
        ids = np.full((n, t), self.pad_id, dtype=np.int64)
        ids[:, 0] = self.sos_id
        ids[np.arange(n), lengths - 1] = self.eos_id
        rank = np.arange(len(idx)) - (np.cumsum(per) - per)[s]  # position of each lane in its scene
        col = 1 + LANE_TOKENS * rank
        ids[s, col] = self.sep_id
        ids[s[:, None], col[:, None] + np.arange(1, LANE_TOKENS)] = tok
        return ids, lengths, idx, np.stack([dropped, clipped, n_collapsed]), ctrl

    # ------------------------------------------------------------------ decode
    def parse(self, ids: np.ndarray, strict: bool = True) -> tuple[np.ndarray, int]:
        """Split a sequence into its (M, 4) point tokens.

        Args:
            ids: (T,) ids; trailing PAD allowed after EOS.
            strict: raise `TokenizerError` on any grammar violation; otherwise keep every well-formed
                lane group before the first violation and count the malformed ones.

        Returns:
            (M, 4) point tokens and the number of malformed (dropped) lane groups.
        """
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        n = len(ids)

        def fail(msg: str) -> tuple[np.ndarray, int]:
            if strict:
                raise TokenizerError(f"token sequence (length {n}): {msg}")
            return np.zeros((0, 4), np.int64), 0

        if n == 0 or ids[0] != self.sos_id:
            return fail(f"must start with SOS={self.sos_id}, got {ids[:1].tolist()}")
        bad_id = (ids < 0) | (ids >= self.vocab_size)
        if strict and bad_id.any():
            pos = int(np.flatnonzero(bad_id)[0])
            raise TokenizerError(f"token sequence (length {n}): unknown id {int(ids[pos])} at position {pos}")
        eos = np.flatnonzero(ids == self.eos_id)
        end = int(eos[0]) if len(eos) else n
        if strict:
            if not len(eos):
                raise TokenizerError(f"token sequence (length {n}): truncated, no EOS")
            if (ids[end + 1 :] != self.pad_id).any():
                raise TokenizerError(f"token sequence (length {n}): non-PAD tokens after EOS at {end}")
        body = ids[1:end]
        n_full = len(body) // LANE_TOKENS
        groups = body[: n_full * LANE_TOKENS].reshape(n_full, LANE_TOKENS)
        ok = (groups[:, 0] == self.sep_id) & (groups[:, 1:] >= NUM_SPECIAL).all(axis=1)
        ok &= (groups[:, 1:] < self.vocab_size).all(axis=1)
        tail = len(body) - n_full * LANE_TOKENS
        if strict:
            if tail:
                raise TokenizerError(
                    f"token sequence (length {n}): EOS at position {end} breaks the period of {LANE_TOKENS} "
                    f"({tail} stray tokens)"
                )
            if not ok.all():
                g = int(np.flatnonzero(~ok)[0])
                raise TokenizerError(
                    f"token sequence (length {n}): lane group {g} "
                    f"(positions {1 + g * LANE_TOKENS}..{g * LANE_TOKENS + LANE_TOKENS}) "
                    f"is {groups[g].tolist()}, expected SEP then 4 point tokens"
                )
            return groups[:, 1:], 0
        first_bad = int(np.flatnonzero(~ok)[0]) if not ok.all() else n_full
        dropped = (n_full - first_bad) + (1 if tail else 0)
        return groups[:first_bad, 1:], dropped

    def decode(self, ids: np.ndarray, strict: bool = True, name: str = "") -> LaneGraph:
        """(T,) ids -> LaneGraph with k points per lane and edges by the endpoint rule.

        With strict=False, malformed or degenerate lanes are dropped and counted in
        `skips['malformed_lanes']` / `skips['degenerate_lanes']` (degenerate = all four control points
        in one cell, a lane without length).
        """
        tokens, dropped = self.parse(ids, strict=strict)
        return self.decode_points(tokens, dropped=dropped, strict=strict, name=name)

    def decode_points(self, tokens: np.ndarray, dropped: int = 0, strict: bool = True, name: str = "") -> LaneGraph:
        """(M, 4) point tokens -> LaneGraph (see `decode`)."""
        ctrl = self.tokens_to_control(tokens)  # (M, 4, 2)
        lanes = evaluate_bezier(ctrl, self.k).astype(np.float32)  # (M, k, 2)
        skips = {"malformed_lanes": dropped} if dropped else {}
        if len(lanes):
            length = np.linalg.norm(np.diff(lanes, axis=1), axis=-1).sum(axis=1)
            degenerate = length < MIN_LANE_LENGTH
            if degenerate.any():
                if strict:
                    raise TokenizerError(f"lane(s) {np.flatnonzero(degenerate)[:10].tolist()} have zero length")
                skips["degenerate_lanes"] = int(degenerate.sum())
                lanes, ctrl = lanes[~degenerate], ctrl[~degenerate]
        edges = self.endpoint_edges(lanes)
        return LaneGraph(lanes, edges, name=name, skips=skips)

    def endpoint_edges(self, lanes: np.ndarray) -> np.ndarray:
        """(M, K, 2) lanes -> (E, 2) edges i -> j where |end(i) - start(j)| <= endpoint_eps, i != j."""
        m = len(lanes)
        if m == 0:
            return np.zeros((0, 2), np.int64)
        d = np.linalg.norm(lanes[:, -1, None, :] - lanes[None, :, 0, :], axis=-1)  # (M, M)
        close = d <= self.endpoint_eps
        np.fill_diagonal(close, False)
        return np.argwhere(close).astype(np.int64)

    def decode_batch(self, ids: np.ndarray, strict: bool = False) -> list[LaneGraph]:
        """(B, T) ids -> B LaneGraphs (lenient by default: model outputs)."""
        return [self.decode(row, strict=strict) for row in np.asarray(ids)]
