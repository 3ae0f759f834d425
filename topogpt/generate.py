"""Batched, grammar-constrained decoding of lane sequences (free functions, litgpt `generate` style).

The lane grammar ``<SOS> (<SEP> t0 t1 t2 t3)* <EOS> <PAD>*`` is enforced with logit masks, so every
output parses: position 0 is SOS (given); at lane position p >= 1 with r = (p - 1) % 5, r == 0 allows
{SEP, EOS} (only EOS once `max_lanes` lanes exist), r in 1..4 allows point tokens only; after EOS a
row emits PAD. Every row of a batch sits at the same position (the grammar's period is fixed), so one
KV-cache write position serves the whole batch. The "all rows finished" check costs a device sync,
so it runs only every `stop_check_every` steps.

Lane confidence (our choice, docs/design.md "lane confidence"): exp of the mean log-probability of the
lane's 5 tokens (its SEP and its 4 control points) under the grammar-masked distribution at
temperature 1 (no top-k), whatever the sampling settings. The SEP term carries the model's belief
that the lane exists at all; `lane_confidence(..., include_sep=False)` gives the 4-point variant.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from topogpt.data.scene.bev import LANE_TOKENS, NUM_SPECIAL, SpecialToken, lane_groups, max_length
from topogpt.data.scene.geometry import bernstein, unit_steps
from topogpt.data.scene.lane_graph import LaneGraph
from topogpt.data.scene.tokenizer import LaneTokenizer

PAD, SOS, SEP, EOS = (int(t) for t in (SpecialToken.PAD, SpecialToken.SOS, SpecialToken.SEP, SpecialToken.EOS))

#: step_fn(tokens (B,), lane_pos) -> (B, V) logits for lane position lane_pos + 1.
StepFn = Callable[[torch.Tensor, int], torch.Tensor]


class LaneConstraints:
    """Lane-level decoding constraints that every tokenized scene satisfies, beyond the grammar.

    Two properties of the tokenizer's output, enforced with per-row logit masks (our choice; the paper
    only states the grammar). Both are checked against real scenes in the tests (`violations`).

    - **order** (`order_tol` metres, None = off): lanes are sorted on their bucketed xmin
      (`spatial_order`), so no endpoint of lane j+1 lies left of lane j's xmin by more than the sort
      bucket. Lane j's xmin is taken from its decoded curve (the tokenizer's K points of the Bezier of
      its bin centres), which differs from the source polyline by the fit and quantisation errors;
      `order_tol` covers the bucket and those errors. Only endpoints are masked: they lie on the curve,
      inner control points need not. With the tokenizer's `sort_key="start"` the rule is on the start
      token alone: lane j+1 may not start left of lane j's start (its bin centre) by more than
      `order_tol`.
    - **distinct** (`distinct_radius` bins, None = off): no lane repeats an earlier lane of its scene,
      i.e. has its start and end within `distinct_radius` bins (Chebyshev) of that lane's start and
      end. The end token is masked where it would close such a repeat.

    A row whose every point token is masked keeps the unconstrained point set for that slot (the
    constraint is dropped for that token rather than the grammar broken).

    One more option changes tokens rather than masking them (our choice, docs/design.md "endpoint snapping at
    decoding"):

    - **snap** (`snap_radius` bins, None = off): a lane's start or end token that lands within `snap_radius` bins
      (Chebyshev) of an endpoint cell already emitted in its scene (any earlier lane's start or end; for the end,
      not its own start) is replaced by that cell, the one the model scores highest among them within the allowed
      set. Connected lanes share their endpoint exactly, so the endpoint rule (0.5 m) links them; a model that puts
      a successor's start one bin off its predecessor's end loses the edge without it. The token's log-probability
      is the snapped token's under the same distribution.

    Args:
        tokenizer: the `LaneTokenizer` of the model (grid, bin centres, points per decoded lane).
        order_tol: see above, metres; None (default): off.
        distinct_radius: see above, bins; None (default): off.
        snap_radius: see above, bins; None (default): off.
    """

    def __init__(
        self,
        tokenizer: LaneTokenizer,
        order_tol: float | None = None,
        distinct_radius: int | None = None,
        snap_radius: int | None = None,
    ):
        if order_tol is not None and order_tol < 0:
            raise ValueError(f"LaneConstraints: order_tol must be >= 0 metres or None, got {order_tol}")
        if distinct_radius is not None and distinct_radius < 0:
            raise ValueError(f"LaneConstraints: distinct_radius must be >= 0 bins or None, got {distinct_radius}")
        if snap_radius is not None and snap_radius < 0:
            raise ValueError(f"LaneConstraints: snap_radius must be >= 0 bins or None, got {snap_radius}")
        self.tokenizer = tokenizer
        self.order_tol, self.distinct_radius, self.snap_radius = order_tol, distinct_radius, snap_radius

    @property
    def active(self) -> bool:
        """Whether any constraint is on."""
        return self.order_tol is not None or self.distinct_radius is not None or self.snap_radius is not None

    def start(self, batch_size: int, vocab_size: int, max_lanes: int, device=None) -> _ConstraintState:
        """A fresh per-decode state."""
        return _ConstraintState(self, batch_size, vocab_size, max_lanes, device)

    def violations(self, ids: torch.Tensor) -> torch.Tensor:
        """(B, T) grammar-conform ids -> (B, T) bool: tokens these constraints would have masked.

        Replays the sequences through the decoding state (teacher forcing), e.g. to check that
        tokenized ground truth never violates them.
        """
        b, t = ids.shape
        vocab = self.tokenizer.vocab_size
        state = self.start(b, vocab, max(lane_groups(ids).shape[1], 1), ids.device)
        out = torch.zeros_like(ids, dtype=torch.bool)
        rows = torch.arange(b, device=ids.device)
        for p in range(1, t):
            if (p - 1) % LANE_TOKENS == 0:
                continue
            tok = ids[:, p]
            mask = state.mask(p)
            if mask is not None:
                out[:, p] = (tok >= NUM_SPECIAL) & ~mask[rows, tok.clamp(0, vocab - 1)]
            state.observe(p, tok)
        return out


class _ConstraintState:
    """Per-decode state of `LaneConstraints`: the decoded lanes' end cells and the last lane's sort x."""

    def __init__(self, c: LaneConstraints, b: int, vocab_size: int, max_lanes: int, device) -> None:
        tok = c.tokenizer
        self.bev = tok.bev
        self.grid = tok.bev.point_grid
        if vocab_size != tok.vocab_size:
            raise ValueError(
                f"LaneConstraints: vocab_size {vocab_size} does not match the constraints' grid "
                f"{self.grid[0]} x {self.grid[1]} (+{NUM_SPECIAL} special tokens); "
                "build them from the model's tokenizer"
            )
        self.c = c
        ids = torch.arange(vocab_size, device=device)
        self.cell, self.is_point = self.bev.token_cells(ids)  # (V,) each
        self.qx = self.bev.cell_bins(self.cell)[0]  # (V,)
        # x of every cell's centre (the tokenizer's de-quantisation) and the Bezier basis of a decoded lane
        centre_x = self.bev.tokens_to_points(np.arange(NUM_SPECIAL, vocab_size))[:, 0]  # (C,) metres
        self.centre_x = torch.as_tensor(centre_x, dtype=torch.float32, device=device)
        # (K, 4): the decoded curve's points from its four token points (through the control points)
        basis = bernstein(unit_steps(tok.k)) @ tok.token_to_control
        self.basis = torch.as_tensor(basis, dtype=torch.float32, device=device)
        self.by_start = tok.sort_key == "start"
        self.end_pos = 1 + tok.end_slot  # lane position (1..4) of the end token
        self.order_slots = (1,) if self.by_start else (1, self.end_pos)  # lane positions the order rule masks
        self.key_x = torch.full((b,), -math.inf, device=device)  # (B,) metres: the last lane's xmin / start x
        self.ends = torch.zeros((b, max_lanes, 2), dtype=torch.long, device=device)  # (B, M, [start, end]) cells
        self.lane = torch.zeros((b, 4), dtype=torch.long, device=device)  # current lane's cells
        self.count = 0  # lanes completed (the same for every row: the grammar's period is fixed)

    def mask(self, p: int) -> torch.Tensor | None:
        """(B, V) bool allowed point ids at lane position p (None: unconstrained)."""
        r = (p - 1) % LANE_TOKENS
        c = self.c
        allowed = None
        if r in self.order_slots and c.order_tol is not None and self.count > 0:
            lo = torch.floor((self.key_x - c.order_tol - self.bev.x_range[0]) / float(self.bev.bin_size[0]))  # (B,)
            allowed = self.qx[None] >= lo[:, None]  # (B, V)
        if r == self.end_pos and c.distinct_radius is not None and self.count > 0:
            repeat = self._repeats()
            allowed = ~repeat if allowed is None else allowed & ~repeat
        if allowed is None:
            return None
        allowed = allowed & self.is_point[None]
        return torch.where(allowed.any(-1, keepdim=True), allowed, self.is_point[None])  # nothing left: dropped

    def _repeats(self) -> torch.Tensor:
        """(B, V) bool: end tokens that would repeat an earlier lane of the row (scattered, O(B m r^2))."""
        (nx, ny), rad, bev = self.grid, int(self.c.distinct_radius), self.bev
        prev = self.ends[:, : self.count]  # (B, m, 2) start / end cells
        sx, sy = bev.cell_bins(prev[..., 0])  # (B, m)
        qx, qy = bev.cell_bins(self.lane[:, :1])  # (B, 1): this lane's start
        near_start = torch.maximum((sx - qx).abs(), (sy - qy).abs()) <= rad  # (B, m)
        off = torch.arange(-rad, rad + 1, device=prev.device)
        ex, ey = bev.cell_bins(prev[..., 1])  # (B, m) each earlier end
        ex = ex[..., None, None] + off[:, None]  # (B, m, 2r+1, 1): cells around each earlier end
        ey = ey[..., None, None] + off[None, :]  # (B, m, 1, 2r+1)
        ok = near_start[..., None, None] & (ex >= 0) & (ex < nx) & (ey >= 0) & (ey < ny)
        ids = bev.bins_to_ids(ex.clamp(0, nx - 1), ey.clamp(0, ny - 1))  # (B, m, ., .)
        ids, ok = torch.broadcast_tensors(ids, ok)
        b = ids.shape[0]
        hits = torch.zeros((b, self.is_point.shape[0]), dtype=torch.int32, device=prev.device)
        hits.scatter_add_(1, ids.reshape(b, -1), ok.reshape(b, -1).to(torch.int32))
        return hits > 0

    def snap(self, p: int, tok: torch.Tensor, logits: torch.Tensor, allowed: torch.Tensor) -> torch.Tensor | None:
        """(B,) tokens chosen at lane position p -> the snapped tokens (`LaneConstraints` snap), None when off here."""
        rad = self.c.snap_radius
        if rad is None or self.count == 0 or (p - 1) % LANE_TOKENS not in (1, self.end_pos):
            return None
        bev, b = self.bev, tok.shape[0]
        prev = self.ends[:, : min(self.count, self.ends.shape[1])].reshape(b, -1)  # (B, 2m) earlier endpoint cells
        tx, ty = bev.cell_bins(prev)
        qx, qy = bev.cell_bins(bev.token_cells(tok)[0][:, None])  # (B, 1)
        near = torch.maximum((tx - qx).abs(), (ty - qy).abs()) <= int(rad)  # (B, 2m)
        if (p - 1) % LANE_TOKENS == self.end_pos:
            near &= prev != self.lane[:, :1]  # never the lane's own start: no zero-length lane, no self-loop
        ids = bev.bins_to_ids(tx, ty)  # (B, 2m) token ids of the targets
        near &= allowed.expand(b, -1).gather(1, ids)
        score = logits.float().gather(1, ids).masked_fill(~near, -math.inf)
        best = ids.gather(1, score.argmax(1, keepdim=True))[:, 0]
        return torch.where(near.any(1), best, tok)

    def observe(self, p: int, tok: torch.Tensor) -> None:
        """Record the (B,) tokens chosen at lane position p."""
        r = (p - 1) % LANE_TOKENS
        if r == 0:
            return
        self.lane[:, r - 1] = self.bev.token_cells(tok)[0]
        if r == 4:
            if self.count < self.ends.shape[1]:
                self.ends[:, self.count] = self.lane[:, [0, self.end_pos - 1]]
            if self.by_start:
                self.key_x = self.centre_x[self.lane[:, 0]]  # (B,) the start's bin centre
            else:
                self.key_x = (self.centre_x[self.lane] @ self.basis.T).amin(-1)  # (B, 4) -> (B,) the curve's xmin
            self.count += 1


@dataclass
class GenerationOutput:
    """What `generate` returns."""

    ids: torch.Tensor
    """(B, T) int64 sequences, SOS first, PAD after EOS; T <= 2 + 5 * max_lanes."""
    logprobs: torch.Tensor
    """(B, T) float32 log-prob of each token under the masked distribution at temperature 1 (0 at SOS / PAD)."""
    lane_confidence: torch.Tensor
    """(B, max_lanes_generated) float32 per-lane confidence in (0, 1]; 0 where the row has no such lane."""
    num_lanes: torch.Tensor
    """(B,) int64 lanes per row."""
    graphs: list[LaneGraph] | None = None
    """Decoded graphs with `scores` = lane confidence (when a tokenizer was given)."""


def grammar_masks(vocab_size: int, device=None) -> dict[str, torch.Tensor]:
    """(V,) bool masks of allowed ids: 'sep' (SEP or EOS), 'eos' (EOS only), 'point', 'pad'."""
    ids = torch.arange(vocab_size, device=device)
    return {
        "sep": (ids == SEP) | (ids == EOS),
        "eos": ids == EOS,
        "point": ids >= NUM_SPECIAL,
        "pad": ids == PAD,
    }


def allowed_at(lane_pos: int, max_lanes: int, masks: dict[str, torch.Tensor]) -> torch.Tensor:
    """(V,) bool mask of the ids allowed at lane position `lane_pos` >= 1 (rows not yet finished)."""
    r, g = (lane_pos - 1) % LANE_TOKENS, (lane_pos - 1) // LANE_TOKENS
    if r == 0:
        return masks["sep"] if g < max_lanes else masks["eos"]
    return masks["point"]


def select_tokens(
    logits: torch.Tensor,
    allowed: torch.Tensor,
    temperature: float = 0.0,
    top_k: int | None = None,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Greedy (temperature 0) or sampled next tokens within the allowed set.

    Args:
        logits: (B, V) raw logits.
        allowed: (V,) or (B, V) bool.
        temperature: 0 for greedy; else logits / temperature are sampled.
        top_k: keep only the k most likely allowed ids when sampling.
        generator: RNG for sampling.

    Returns:
        (B,) chosen ids and (B,) their log-prob under the masked distribution at temperature 1.
    """
    masked = logits.float().masked_fill(~allowed, -math.inf)  # (B, V)
    logp = torch.log_softmax(masked, dim=-1)
    if temperature <= 0:
        nxt = masked.argmax(dim=-1)
    else:
        scaled = masked / temperature
        if top_k is not None and top_k < scaled.shape[-1]:
            kth = torch.topk(scaled, top_k, dim=-1).values[:, -1:]  # (B, 1)
            scaled = scaled.masked_fill(scaled < kth, -math.inf)
        probs = torch.softmax(scaled, dim=-1)
        nxt = torch.multinomial(probs, 1, generator=generator)[:, 0]
    return nxt, logp.gather(1, nxt[:, None])[:, 0]


@torch.no_grad()
def constrained_decode(
    step_fn: StepFn,
    batch_size: int,
    vocab_size: int,
    max_lanes: int,
    device=None,
    temperature: float = 0.0,
    top_k: int | None = None,
    stop_check_every: int = 10,
    generator: torch.Generator | None = None,
    constraints: LaneConstraints | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The decoding loop behind `generate`, over any logits source.

    Args:
        step_fn: (tokens (B,), lane_pos) -> (B, V) logits for position lane_pos + 1; called first
            with the SOS column at lane_pos 0 (the prefill), then with each chosen token.
        batch_size: B.
        vocab_size: V (unpadded; point ids are [NUM_SPECIAL, V)).
        max_lanes: lane cap; the longest output is 2 + 5 * max_lanes tokens.
        device: device of the outputs.
        temperature, top_k, generator: see `select_tokens`.
        stop_check_every: steps between "every row finished" checks (each is a device sync).
        constraints: optional lane-level constraints (`LaneConstraints`) on top of the grammar.

    Returns:
        (B, T) int64 ids and (B, T) float32 log-probs (0 at SOS and PAD).
    """
    total = max_length(max_lanes)
    masks = grammar_masks(vocab_size, device)
    ids = torch.full((batch_size, total), PAD, dtype=torch.long, device=device)
    logps = torch.zeros((batch_size, total), dtype=torch.float32, device=device)
    ids[:, 0] = SOS
    done = torch.zeros(batch_size, dtype=torch.bool, device=device)
    length = total
    state = constraints.start(batch_size, vocab_size, max_lanes, device) if constraints and constraints.active else None
    for p in range(1, total):
        logits = step_fn(ids[:, p - 1], p - 1)  # (B, V)
        allowed = allowed_at(p, max_lanes, masks)
        if state is not None and (lane_mask := state.mask(p)) is not None:
            allowed = lane_mask  # (B, V), point ids only, like the grammar's slot
        nxt, lp = select_tokens(logits, allowed, temperature, top_k, generator)
        if state is not None:
            if (snapped := state.snap(p, nxt, logits, allowed)) is not None:
                logp = torch.log_softmax(logits.float().masked_fill(~allowed, -math.inf), dim=-1)
                nxt, lp = snapped, logp.gather(1, snapped[:, None])[:, 0]
            state.observe(p, nxt)
        nxt = nxt.masked_fill(done, PAD)
        ids[:, p] = nxt
        logps[:, p] = lp.masked_fill(done, 0.0)
        done |= nxt == EOS
        if p % stop_check_every == 0 and bool(done.all()):
            length = p + 1
            break
    return ids[:, :length], logps[:, :length]


def lane_confidence(
    ids: torch.Tensor, logprobs: torch.Tensor, include_sep: bool = True
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-lane confidence exp(mean log-prob of the lane's tokens).

    Args:
        ids: (B, T) grammar-conform ids.
        logprobs: (B, T) per-token log-probs.
        include_sep: average over SEP + 4 points (default) or the 4 points only.

    Returns:
        (B, M) confidences (0 where a row has fewer lanes) and (B,) lane counts, M = (T - 2) // 5 (>= 0).
    """
    groups, lp = lane_groups(ids), lane_groups(logprobs)  # (B, T) -> (B, M, 5) each
    exists = groups[:, :, 0] == SEP  # (B, M)
    lp = lp if include_sep else lp[:, :, 1:]
    conf = lp.mean(dim=-1).exp() * exists  # (B, M)
    return conf, exists.sum(dim=1)


def decode_graphs(
    tokenizer: LaneTokenizer, ids: torch.Tensor, confidence: torch.Tensor | None = None, names=None
) -> list[LaneGraph]:
    """(B, T) ids -> B LaneGraphs through the tokenizer, `scores` = per-lane confidence.

    Each row is parsed leniently (`tokenizer.parse(strict=False)`: the well-formed lanes before the first
    violation; all of them for `generate` outputs) and decoded by `tokenizer.decode_points`. Lanes whose four
    control points share one cell have no length; the tokenizer drops and counts them
    (`skips['degenerate_lanes']`), and their confidences are dropped alike.
    """
    conf_np = None if confidence is None else confidence.detach().float().cpu().numpy()
    out = []
    for i, row in enumerate(ids.detach().cpu().numpy()):
        name = names[i] if names is not None else f"generated[{i}]"
        tok, dropped = tokenizer.parse(row, strict=False)  # (M, 4) point tokens
        g = tokenizer.decode_points(tok, dropped=dropped, strict=False, name=name)
        if conf_np is not None and not dropped:
            keep = ~(tok == tok[:, :1]).all(axis=1)
            scores = conf_np[i, : len(tok)][keep].astype(np.float32)
            if len(scores) == g.num_lanes:  # fresh graph, shape checked: set in place, no re-validation
                g.scores = scores
        out.append(g)
    return out


@torch.no_grad()
def generate(
    alst: torch.nn.Module,
    prefix: torch.Tensor,
    grid: tuple[int, int],
    tokenizer=None,
    *,
    max_lanes: int | None = None,
    temperature: float = 0.0,
    top_k: int | None = None,
    stop_check_every: int = 10,
    use_cache: bool = True,
    generator: torch.Generator | None = None,
    include_sep: bool = True,
    constraints: LaneConstraints | None = None,
) -> GenerationOutput:
    """Generate lane sequences conditioned on scene tokens.

    Args:
        alst: a `topogpt.models.ALST` (or a variant).
        prefix: (B, N, D) scene tokens (`SceneEncoder` output, its null tokens, or adapted BEV tokens).
        grid: (rows, cols) of the prefix.
        tokenizer: a `LaneTokenizer`; when given, `graphs` holds the decoded LaneGraphs.
        max_lanes: lane cap; default tokenizer.max_lanes, else (block_size - 2) // 5.
        temperature: 0 = greedy.
        top_k: top-k filter when sampling.
        stop_check_every: steps between "all finished" checks.
        use_cache: KV-cached decoding (default) or a full recompute every step (reference / benchmark).
        generator: RNG for sampling.
        include_sep: lane confidence over SEP + 4 points (default) or the 4 points.
        constraints: lane-level constraints on top of the grammar (`LaneConstraints`; default none).

    Returns:
        GenerationOutput.
    """
    cfg = alst.config
    b = prefix.shape[0]
    if max_lanes is None:
        max_lanes = tokenizer.max_lanes if tokenizer is not None else (cfg.block_size - 2) // LANE_TOKENS  # SOS, EOS
    if max_length(max_lanes) > cfg.block_size + 1:
        raise ValueError(
            f"generate: max_lanes={max_lanes} needs {max_length(max_lanes)} tokens, block_size={cfg.block_size}"
        )
    was_training = alst.training
    try:
        alst.eval()
        context = alst.condition(prefix, grid)  # what the prefix gives embeddings and head (model variants)
        if use_cache:
            alst.set_kv_cache(b, device=prefix.device)

            def step(tok: torch.Tensor, pos: int) -> torch.Tensor:
                if pos == 0:
                    return alst.prefill(prefix, tok[:, None], grid, context)
                return alst.decode_step(tok, pos, grid, context)

        else:
            history: list[torch.Tensor] = []

            def step(tok: torch.Tensor, pos: int) -> torch.Tensor:
                history.append(tok)
                return alst(prefix, torch.stack(history, dim=1), grid, last_only=True, context=context)

        ids, logps = constrained_decode(
            step, b, cfg.vocab_size, max_lanes, prefix.device, temperature, top_k, stop_check_every, generator,
            constraints,
        )  # fmt: skip
    finally:
        alst.clear_kv_cache()
        alst.train(was_training)
    conf, n = lane_confidence(ids, logps, include_sep)
    graphs = decode_graphs(tokenizer, ids, conf) if tokenizer is not None else None
    return GenerationOutput(ids=ids, logprobs=logps, lane_confidence=conf, num_lanes=n, graphs=graphs)
