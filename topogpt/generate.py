"""Batched, grammar-constrained decoding of lane sequences (free functions, litgpt `generate` style).

The lane grammar ``<SOS> (<SEP> t0 t1 t2 t3)* <EOS> <PAD>*`` is enforced with logit masks, so every
output parses: position 0 is SOS (given); at lane position p >= 1 with r = (p - 1) % 5, r == 0 allows
{SEP, EOS} (only EOS once `max_lanes` lanes exist), r in 1..4 allows point tokens only; after EOS a
row emits PAD. Every row of a batch sits at the same position (the grammar's period is fixed), so one
KV-cache write position serves the whole batch. The "all rows finished" check costs a device sync,
so it runs only every `stop_check_every` steps.

Lane confidence (our choice, DESIGN.md "lane confidence"): exp of the mean log-probability of the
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

from topogpt.data.lane_graph import LaneGraph
from topogpt.types import NUM_SPECIAL, SpecialToken

PAD, SOS, SEP, EOS = (int(t) for t in (SpecialToken.PAD, SpecialToken.SOS, SpecialToken.SEP, SpecialToken.EOS))
GROUP = 5  # SEP + 4 control-point tokens

#: step_fn(tokens (B,), lane_pos) -> (B, V) logits for lane position lane_pos + 1.
StepFn = Callable[[torch.Tensor, int], torch.Tensor]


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
    r, g = (lane_pos - 1) % GROUP, (lane_pos - 1) // GROUP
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

    Returns:
        (B, T) int64 ids and (B, T) float32 log-probs (0 at SOS and PAD).
    """
    total = 2 + GROUP * max_lanes
    masks = grammar_masks(vocab_size, device)
    ids = torch.full((batch_size, total), PAD, dtype=torch.long, device=device)
    logps = torch.zeros((batch_size, total), dtype=torch.float32, device=device)
    ids[:, 0] = SOS
    done = torch.zeros(batch_size, dtype=torch.bool, device=device)
    length = total
    for p in range(1, total):
        logits = step_fn(ids[:, p - 1], p - 1)  # (B, V)
        nxt, lp = select_tokens(logits, allowed_at(p, max_lanes, masks), temperature, top_k, generator)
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
    b, t = ids.shape
    m = max((t - 2) // GROUP, 0)
    groups = ids[:, 1 : 1 + GROUP * m].reshape(b, m, GROUP)  # (B, T) -> (B, M, 5)
    lp = logprobs[:, 1 : 1 + GROUP * m].reshape(b, m, GROUP)  # (B, T) -> (B, M, 5)
    exists = groups[:, :, 0] == SEP  # (B, M)
    lp = lp if include_sep else lp[:, :, 1:]
    conf = lp.mean(dim=-1).exp() * exists  # (B, M)
    return conf, exists.sum(dim=1)


def decode_graphs(tokenizer, ids: torch.Tensor, confidence: torch.Tensor | None = None, names=None) -> list[LaneGraph]:
    """(B, T) ids -> B LaneGraphs through the tokenizer, `scores` = per-lane confidence.

    Rows that follow the grammar (all `generate` outputs) go straight to `tokenizer.decode_points`
    with their (M, 4) point tokens; any other row goes through the lenient `tokenizer.decode`.
    Lanes whose four control points share one cell have no length; the tokenizer drops and counts them
    (`skips['degenerate_lanes']`), and their confidences are dropped alike.
    """
    ids_np = ids.detach().cpu().numpy()
    b, t = ids_np.shape
    conf_np = None if confidence is None else confidence.detach().float().cpu().numpy()
    is_eos = ids_np == EOS
    has_eos = is_eos.any(axis=1)
    eos = np.where(has_eos, is_eos.argmax(axis=1), t)
    pos = np.arange(t)[None]
    body = (pos >= 1) & (pos < eos[:, None])
    sep_slot = (pos - 1) % GROUP == 0
    ok = has_eos & ((eos - 1) % GROUP == 0) & (ids_np[:, 0] == SOS)
    ok &= ~(body & sep_slot & (ids_np != SEP)).any(axis=1)
    ok &= ~(body & ~sep_slot & ((ids_np < NUM_SPECIAL) | (ids_np >= tokenizer.vocab_size))).any(axis=1)
    ok &= ~((pos > eos[:, None]) & (ids_np != PAD)).any(axis=1)
    out = []
    for i, row in enumerate(ids_np):
        name = names[i] if names is not None else f"generated[{i}]"
        if not ok[i]:
            out.append(tokenizer.decode(row, strict=False, name=name))
            continue
        n = (int(eos[i]) - 1) // GROUP
        tok = row[1 : 1 + GROUP * n].reshape(n, GROUP)[:, 1:]  # (M, 4)
        g = tokenizer.decode_points(tok, strict=False, name=name)
        if conf_np is not None:
            keep = ~(tok == tok[:, :1]).all(axis=1)
            scores = conf_np[i, :n][keep].astype(np.float32)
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
) -> GenerationOutput:
    """Generate lane sequences conditioned on scene tokens.

    Args:
        alst: an `topogpt.models.ALST`.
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

    Returns:
        GenerationOutput.
    """
    cfg = alst.config
    b = prefix.shape[0]
    if max_lanes is None:
        max_lanes = tokenizer.max_lanes if tokenizer is not None else (cfg.block_size - 2) // GROUP
    if 2 + GROUP * max_lanes > cfg.block_size + 1:
        raise ValueError(
            f"generate: max_lanes={max_lanes} needs {2 + GROUP * max_lanes} tokens, block_size={cfg.block_size}"
        )
    was_training = alst.training
    alst.eval()
    if use_cache:
        alst.set_kv_cache(b, device=prefix.device)

        def step(tok: torch.Tensor, pos: int) -> torch.Tensor:
            if pos == 0:
                return alst.prefill(prefix, tok[:, None], grid)
            return alst.decode_step(tok, pos, grid)

    else:
        history: list[torch.Tensor] = []

        def step(tok: torch.Tensor, pos: int) -> torch.Tensor:
            history.append(tok)
            return alst(prefix, torch.stack(history, dim=1), grid, last_only=True)

    try:
        ids, logps = constrained_decode(
            step, b, cfg.vocab_size, max_lanes, prefix.device, temperature, top_k, stop_check_every, generator
        )
    finally:
        if use_cache:
            alst.clear_kv_cache()
        alst.train(was_training)
    conf, n = lane_confidence(ids, logps, include_sep)
    graphs = decode_graphs(tokenizer, ids, conf) if tokenizer is not None else None
    return GenerationOutput(ids=ids, logprobs=logps, lane_confidence=conf, num_lanes=n, graphs=graphs)
