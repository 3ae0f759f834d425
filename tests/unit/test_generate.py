"""Constrained decoding: every output parses, the grammar holds, the stop check, confidences."""

import math

import numpy as np
import pytest
import torch

from topogpt.config import ModelConfig
from topogpt.data.scene.bev import BEVGrid
from topogpt.data.scene.lane_graph import LaneGraph
from topogpt.data.scene.tokenizer import LaneTokenizer
from topogpt.generate import (
    EOS,
    PAD,
    SEP,
    SOS,
    LaneConstraints,
    constrained_decode,
    decode_graphs,
    generate,
    lane_confidence,
    select_tokens,
)
from topogpt.models import ALST, SceneEncoder


def random_step(batch: int, vocab: int, gen: torch.Generator, sep_bias: torch.Tensor | None = None, calls=None):
    """Random logits with a per-row scale (peaked and flat rows) and an optional per-row SEP bias."""
    scale = torch.rand(batch, 1, generator=gen) * 6
    big = torch.zeros(batch, vocab)

    def step(tok, pos):
        if calls is not None:
            calls.append(pos)
        logits = torch.randn(batch, vocab, generator=gen) * scale
        logits[:, PAD] += 50.0  # PAD is never allowed while a row runs; the mask must beat this
        if sep_bias is not None:
            logits[:, SEP] += sep_bias
        return logits + big

    return step


def check_grammar(ids: torch.Tensor, max_lanes: int) -> None:
    ids = ids.numpy()
    assert (ids[:, 0] == SOS).all()
    assert ((ids == EOS).sum(axis=1) == 1).all()
    eos = (ids == EOS).argmax(axis=1)
    assert ((eos - 1) % 5 == 0).all() and (eos <= 1 + 5 * max_lanes).all()
    pos = np.arange(ids.shape[1])[None]
    after = pos > eos[:, None]
    assert (ids[after] == PAD).all()
    body = (pos >= 1) & (pos < eos[:, None])
    sep_slot = (pos - 1) % 5 == 0
    assert (ids[body & sep_slot] == SEP).all()
    assert (ids[body & ~sep_slot] >= 4).all()


def check_graph(g: LaneGraph, tok: LaneTokenizer) -> None:
    assert isinstance(g, LaneGraph)
    assert g.lanes.shape[1:] == (tok.k, 2) and np.isfinite(g.lanes).all()
    assert (g.lanes[..., 0] >= tok.bev.x_range[0] - 1e-3).all() and (g.lanes[..., 0] <= tok.bev.x_range[1] + 1e-3).all()
    assert (g.lanes[..., 1] >= tok.bev.y_range[0] - 1e-3).all() and (g.lanes[..., 1] <= tok.bev.y_range[1] + 1e-3).all()
    assert g.scores is not None and len(g.scores) == g.num_lanes
    assert ((g.scores > 0) & (g.scores <= 1)).all()
    assert g.edges.shape[1] == 2 and (g.edges < max(g.num_lanes, 1)).all()


def test_10000_random_decodes_all_parse():
    """10,000 batched decodes from random logits (greedy and sampled) all give valid LaneGraphs."""
    tok = LaneTokenizer(BEVGrid(n_bins_x=8, n_bins_y=8), max_lanes=8)  # small vocab keeps 10k rows fast
    gen = torch.Generator().manual_seed(0)
    n = 10_000
    sep_bias = torch.randn(n, generator=gen) * 3  # rows from "stop at once" to "always the cap"
    step = random_step(n // 2, tok.vocab_size, gen, sep_bias[: n // 2])
    greedy_ids, greedy_lp = constrained_decode(step, n // 2, tok.vocab_size, tok.max_lanes)
    step = random_step(n - n // 2, tok.vocab_size, gen, sep_bias[n // 2 :])
    ids2, lp2 = constrained_decode(
        step, n - n // 2, tok.vocab_size, tok.max_lanes, temperature=1.0, top_k=10, generator=gen
    )
    width = max(greedy_ids.shape[1], ids2.shape[1])
    pad = lambda t, v: torch.nn.functional.pad(t, (0, width - t.shape[1]), value=v)  # noqa: E731
    ids = torch.cat([pad(greedy_ids, PAD), pad(ids2, PAD)])
    lp = torch.cat([pad(greedy_lp, 0.0), pad(lp2, 0.0)])
    check_grammar(ids, tok.max_lanes)
    conf, counts = lane_confidence(ids, lp)
    assert counts.min() == 0 and counts.max() == tok.max_lanes  # the whole range of lengths occurs
    graphs = decode_graphs(tok, ids, conf)
    assert len(graphs) == n
    for row, g in zip(ids.numpy(), graphs, strict=True):
        points, dropped = tok.parse(row, strict=True)  # the grammar parses strictly
        assert dropped == 0
        assert g.num_lanes == len(points) - g.skips.get("degenerate_lanes", 0)
        check_graph(g, tok)


def test_full_vocabulary_random_decodes_parse():
    tok = LaneTokenizer(max_lanes=10)
    gen = torch.Generator().manual_seed(1)
    b = 64
    ids, lp = constrained_decode(
        random_step(b, tok.vocab_size, gen), b, tok.vocab_size, tok.max_lanes, temperature=0.7, generator=gen
    )
    check_grammar(ids, tok.max_lanes)
    conf, _ = lane_confidence(ids, lp)
    for g in decode_graphs(tok, ids, conf):
        check_graph(g, tok)


def test_cap_forces_eos():
    gen = torch.Generator().manual_seed(2)
    b, v, cap = 4, 68, 3
    ids, _ = constrained_decode(random_step(b, v, gen, torch.full((b,), 1e4)), b, v, cap)
    assert ids.shape == (b, 2 + 5 * cap)
    assert (ids[:, -1] == EOS).all() and ((ids == SEP).sum(1) == cap).all()


def test_stop_check_runs_every_few_steps():
    """All rows end at step 1; the loop notices at the next check, not at every step, nor at the cap."""
    b, v, cap = 3, 68, 100
    calls: list[int] = []
    gen = torch.Generator().manual_seed(3)
    ids, _ = constrained_decode(random_step(b, v, gen, torch.full((b,), -1e4), calls), b, v, cap, stop_check_every=8)
    assert ids.shape == (b, 9) and (ids[:, 1] == EOS).all() and (ids[:, 2:] == PAD).all()
    assert len(calls) == 8  # steps 1..8, checked at step 8


def test_select_tokens_greedy_and_topk():
    logits = torch.tensor([[9.0, 0.0, 1.0, 3.0, 2.0, 8.0], [9.0, 0.0, 5.0, 0.0, 7.0, 1.0]])
    allowed = torch.tensor([False, False, True, True, True, True])
    nxt, lp = select_tokens(logits, allowed)
    assert nxt.tolist() == [5, 4]
    ref = torch.log_softmax(logits[:, 2:], -1)
    assert torch.allclose(lp, ref[[0, 1], [3, 2]])
    gen = torch.Generator().manual_seed(0)
    for _ in range(5):
        s, _ = select_tokens(logits, allowed, temperature=2.0, top_k=1, generator=gen)
        assert s.tolist() == [5, 4]
        s2, _ = select_tokens(logits, allowed, temperature=5.0, top_k=2, generator=gen)
        assert s2[0].item() in (3, 5) and s2[1].item() in (2, 4)


def test_lane_confidence_hand_computed():
    ids = torch.tensor(
        [[SOS, SEP, 10, 11, 12, 13, SEP, 20, 21, 22, 23, EOS], [SOS, SEP, 10, 11, 12, 13, EOS, 0, 0, 0, 0, 0]]
    )
    lp = torch.zeros(2, 12)
    lp[0, 1:6] = torch.tensor([-0.1, -0.2, -0.3, -0.4, -0.5])
    lp[0, 6:11] = -1.0
    lp[1, 1:6] = -2.0
    conf, n = lane_confidence(ids, lp)
    assert n.tolist() == [2, 1]
    assert torch.allclose(conf, torch.tensor([[math.exp(-0.3), math.exp(-1.0)], [math.exp(-2.0), 0.0]]))
    conf4, _ = lane_confidence(ids, lp, include_sep=False)
    assert math.isclose(conf4[0, 0].item(), math.exp(-0.35), rel_tol=1e-6)


def test_degenerate_lane_scores_stay_aligned():
    tok = LaneTokenizer(BEVGrid(n_bins_x=8, n_bins_y=8))
    a, b = 4 + 9, 4 + 20
    ids = torch.tensor([[SOS, SEP, a, a + 1, a + 2, a + 3, SEP, b, b, b, b, SEP, b, b + 1, b + 9, b + 10, EOS]])
    conf = torch.tensor([[0.9, 0.5, 0.7]])
    (g,) = decode_graphs(tok, ids, conf)
    assert g.num_lanes == 2 and g.skips.get("degenerate_lanes") == 1
    assert np.allclose(g.scores, [0.9, 0.7])


@pytest.mark.parametrize("temperature", [0.0, 1.0])
def test_generate_with_model_and_tokenizer(temperature):
    tok = LaneTokenizer(max_lanes=5)
    cfg = ModelConfig.from_name("topogpt-debug", vocab_size=tok.vocab_size)
    enc, alst = SceneEncoder(cfg), ALST(cfg)
    alst.train()
    prefix, grid = enc(torch.randn(2, 2, 160, 256))
    out = generate(
        alst, prefix.detach(), grid, tok, temperature=temperature, top_k=50, generator=torch.Generator().manual_seed(0)
    )
    assert alst.training  # mode restored
    assert all(blk.attn.kv_cache is None for blk in alst.blocks)  # cache freed
    check_grammar(out.ids, tok.max_lanes)
    assert out.lane_confidence.shape[0] == 2 and len(out.graphs) == 2
    for g, n in zip(out.graphs, out.num_lanes.tolist(), strict=True):
        check_graph(g, tok)
        assert g.num_lanes <= n


# ---------------------------------------------------------------- lane-level constraints


@pytest.mark.parametrize(
    ("sort_key", "point_param", "point_order"),
    [
        ("extent", "control", "paper"),
        ("start", "control", "paper"),
        ("extent", "on_curve", "paper"),
        ("extent", "control", "ends_first"),
        ("start", "on_curve", "ends_first"),
    ],
)
def test_real_scenes_never_violate_order_constraint(carla_small, sort_key, point_param, point_order):
    """Tokenized real CARLA scenes satisfy the sort-order constraint (of either lane order, either point
    parameterisation, either token order: the xmin is the decoded curve's) at a 2.0 m tolerance, and
    the distinct constraint."""
    from topogpt.data.batches.dataset import LaneGraphDataset

    tok = LaneTokenizer(sort_key=sort_key, point_param=point_param, point_order=point_order)
    graphs = [g for split in ("train", "validation") for g in LaneGraphDataset(carla_small / split) if g.num_lanes]
    ids = torch.from_numpy(tok.encode_batch(graphs)[0])
    assert (ids >= 4).sum() > 1000  # enough lanes to mean something
    assert not LaneConstraints(tok, order_tol=2.0, distinct_radius=None).violations(ids).any()
    # the distinct rule flags the same lanes in either token order (real scenes repeat a lane where the crop cuts
    # a fork), each at its end token
    paper = LaneTokenizer(sort_key=sort_key, point_param=point_param)
    ref = torch.from_numpy(paper.encode_batch(graphs)[0])
    distinct = [LaneConstraints(t, order_tol=None, distinct_radius=0) for t in (tok, paper)]
    hit, hit_ref = distinct[0].violations(ids).nonzero(), distinct[1].violations(ref).nonzero()  # (n, [row, pos])
    assert torch.equal(hit[:, 1] % 5, torch.full_like(hit[:, 1], (2 + tok.end_slot) % 5))
    assert torch.equal(hit[:, 0], hit_ref[:, 0]) and torch.equal((hit[:, 1] - 1) // 5, (hit_ref[:, 1] - 1) // 5)
    # the check can fail: with no tolerance some real endpoints (starts) fall left of the previous lane's xmin (start)
    assert LaneConstraints(tok, order_tol=0.0, distinct_radius=None).violations(ids).any()
    # and a sequence in the other lane order breaks it
    other = LaneTokenizer(
        sort_key="start" if sort_key == "extent" else "extent", point_param=point_param, point_order=point_order
    )
    order = LaneConstraints(tok, order_tol=2.0, distinct_radius=None)
    assert order.violations(torch.from_numpy(other.encode_batch(graphs)[0])).any()


def hand_sequence(tok: LaneTokenizer, lanes_q: list[list[tuple[int, int]]]) -> torch.Tensor:
    """(1, T) ids from lanes given as four (qx, qy) cells each."""
    ids = [SOS]
    for lane in lanes_q:
        ids += [SEP] + [int(tok.bev.bins_to_tokens(np.array(q))) for q in lane]
    return torch.tensor([ids + [EOS]])


def test_order_constraint_hand_checked():
    tok = LaneTokenizer(BEVGrid(n_bins_x=16, n_bins_y=16))  # bin_x = 104 / 15 m
    c = LaneConstraints(tok, order_tol=0.0, distinct_radius=None)
    # lane 0 runs along qx 5..9 (xmin at the centre of bin 5); lane 1 starts in bin 5 (allowed), ends in bin 4
    ids = hand_sequence(tok, [[(5, 1), (6, 1), (8, 1), (9, 1)], [(5, 3), (5, 4), (4, 6), (4, 7)]])
    v = c.violations(ids)[0]
    assert v.nonzero()[:, 0].tolist() == [10]  # lane 1's end only; its inner control point in bin 4 is not masked
    loose = LaneConstraints(tok, order_tol=tok.bev.bin_size[0], distinct_radius=None)
    assert not loose.violations(ids).any()


def test_order_constraint_on_start_points_hand_checked():
    """Under sort_key="start" only start tokens are masked: by the previous lane's start, not its xmin."""
    tok = LaneTokenizer(BEVGrid(n_bins_x=16, n_bins_y=16), sort_key="start")
    c = LaneConstraints(tok, order_tol=0.0, distinct_radius=None)
    # lane 0 starts in bin 6 and runs to bin 2; lane 1 starts in bin 6 (allowed), ends in bin 0 (allowed);
    # lane 2 starts in bin 5, left of lane 1's start
    ids = hand_sequence(
        tok,
        [[(6, 1), (5, 1), (3, 1), (2, 1)], [(6, 3), (4, 3), (2, 3), (0, 3)], [(5, 5), (7, 5), (9, 5), (11, 5)]],
    )
    assert c.violations(ids)[0].nonzero()[:, 0].tolist() == [12]  # lane 2's start
    assert not LaneConstraints(tok, order_tol=tok.bev.bin_size[0], distinct_radius=None).violations(ids).any()
    # the same lanes under the paper's order: lane 1's end (bin 0) lies left of lane 0's xmin (bin 2); lane 2's
    # start is right of lane 1's xmin (bin 0)
    paper = LaneConstraints(LaneTokenizer(BEVGrid(n_bins_x=16, n_bins_y=16)), order_tol=0.0, distinct_radius=None)
    assert paper.violations(ids)[0].nonzero()[:, 0].tolist() == [10]


def test_distinct_constraint_masks_the_end_token_of_either_order():
    """With point_order="ends_first" the end is a lane's second point token: a repeat is masked there."""
    tok = LaneTokenizer(BEVGrid(n_bins_x=16, n_bins_y=16), point_order="ends_first")
    lane = [(2, 2), (8, 2), (4, 2), (6, 2)]  # start, end, inner points
    ids = hand_sequence(tok, [lane, lane, [(2, 2), (8, 3), (4, 2), (6, 2)]])

    def hits(t, radius):
        return LaneConstraints(t, order_tol=None, distinct_radius=radius).violations(ids)[0].nonzero()[:, 0].tolist()

    assert hits(tok, 0) == [8]
    assert hits(tok, 1) == [8, 13]
    # the paper's order reads the last token as the end: there all three lanes end in (6, 2), so lanes 1 and 2
    # repeat lane 0 at their last tokens
    paper = LaneTokenizer(BEVGrid(n_bins_x=16, n_bins_y=16))
    assert hits(paper, 0) == [10, 15]


def test_distinct_constraint_hand_checked():
    tok = LaneTokenizer(BEVGrid(n_bins_x=16, n_bins_y=16))
    lane = [(2, 2), (4, 2), (6, 2), (8, 2)]
    near = [(3, 2), (4, 5), (6, 5), (8, 3)]  # start and end one bin off, other inner points
    ids = hand_sequence(tok, [lane, lane, near])
    r0 = LaneConstraints(tok, order_tol=None, distinct_radius=0).violations(ids)[0]
    assert r0.nonzero()[:, 0].tolist() == [10]  # the exact repeat's end
    r1 = LaneConstraints(tok, order_tol=None, distinct_radius=1).violations(ids)[0]
    assert r1.nonzero()[:, 0].tolist() == [10, 15]
    with pytest.raises(ValueError, match="distinct_radius"):
        LaneConstraints(tok, distinct_radius=-1)
    off = LaneConstraints(tok)  # both constraints are off unless asked for
    assert (off.order_tol, off.distinct_radius) == (None, None) and not off.active
    other = LaneTokenizer(BEVGrid(n_bins_x=8, n_bins_y=8))
    with pytest.raises(ValueError, match="does not match the constraints' grid 16 x 16"):
        constrained_decode(
            random_step(2, other.vocab_size, torch.Generator()),
            2,
            other.vocab_size,
            3,
            constraints=LaneConstraints(tok, order_tol=2.0, distinct_radius=0),
        )


def test_constrained_decode_obeys_constraints_and_parses():
    """Random-logit decodes under both constraints: grammar intact, no violation, and they did bind."""
    tok = LaneTokenizer(BEVGrid(n_bins_x=8, n_bins_y=8), max_lanes=12)
    c = LaneConstraints(tok, order_tol=0.0, distinct_radius=1)
    gen = torch.Generator().manual_seed(5)
    b = 256
    ids, lp = constrained_decode(
        random_step(b, tok.vocab_size, gen, torch.full((b,), -2.0)), b, tok.vocab_size, tok.max_lanes, constraints=c
    )
    check_grammar(ids, tok.max_lanes)
    assert not c.violations(ids).any()
    free, _ = constrained_decode(
        random_step(b, tok.vocab_size, torch.Generator().manual_seed(5), torch.full((b,), -2.0)),
        b,
        tok.vocab_size,
        tok.max_lanes,
    )
    assert c.violations(free).any()  # without the masks the same logits break them
    conf, _ = lane_confidence(ids, lp)
    for g in decode_graphs(tok, ids, conf):
        check_graph(g, tok)


def test_constraint_with_nothing_left_falls_back_to_grammar():
    """A row whose every end cell is excluded keeps the grammar's point set instead of an empty one."""
    tok = LaneTokenizer(BEVGrid(n_bins_x=2, n_bins_y=2), max_lanes=6)
    c = LaneConstraints(tok, order_tol=None, distinct_radius=1)  # radius 1 covers the whole grid
    gen = torch.Generator().manual_seed(6)
    ids, _ = constrained_decode(
        random_step(8, tok.vocab_size, gen, torch.full((8,), 1e4)), 8, tok.vocab_size, tok.max_lanes, constraints=c
    )
    check_grammar(ids, tok.max_lanes)
    assert ((ids == SEP).sum(1) == tok.max_lanes).all()


def replay_step(planned: list[int], vocab: int, extra: dict[int, dict[int, float]] | None = None):
    """Logits that put 10 on `planned[pos + 1]` (and `extra[pos + 1]`'s values on other ids) at every step."""

    def step(tok, pos):
        logits = torch.zeros(1, vocab)
        logits[0, planned[pos + 1]] = 10.0
        for i, v in (extra or {}).get(pos + 1, {}).items():
            logits[0, i] = v
        return logits

    return step


def test_snap_hand_checked():
    """A start one bin off an earlier end, and an end one bin off an earlier start, are snapped onto them (the
    endpoint rule then links the lanes); an end next to its own start, and endpoints far from every earlier one,
    are left alone; among two targets the model's higher-scored one is taken, and its log-probability reported."""
    tok = LaneTokenizer(BEVGrid(n_bins_x=16, n_bins_y=16), max_lanes=7)
    cell = lambda q: int(tok.bev.bins_to_tokens(np.array(q)))  # noqa: E731
    lanes = [
        [(2, 2), (4, 2), (6, 2), (8, 2)],  # A
        [(9, 3), (10, 4), (11, 5), (12, 6)],  # B: starts one bin off A's end
        [(0, 8), (1, 6), (1, 4), (2, 3)],  # C: ends one bin off A's start
        [(13, 13), (14, 13), (14, 14), (15, 15)],  # D: far from everything
        [(5, 10), (6, 11), (6, 11), (5, 11)],  # E: ends next to its own start only
        [(9, 1), (10, 0), (11, 0), (12, 0)],  # F: starts next to A's end (8, 2) and B's snapped start, both (8, 2)
        [(4, 10), (3, 12), (2, 13), (1, 15)],  # G: starts next to E's start (5, 10) and E's end (5, 11)
    ]
    planned = hand_sequence(tok, lanes)[0].tolist()
    start_f = 1 + 5 * 5 + 1
    start_g = start_f + 5
    # F's start: the model scores the target (8, 2) below (9, 1) itself, and it is still taken; G's start: of its
    # two targets the model's higher-scored one, E's end
    extra = {start_f: {cell((8, 2)): 4.0}, start_g: {cell((5, 10)): 3.0, cell((5, 11)): 6.0}}
    c = LaneConstraints(tok, snap_radius=1)
    assert c.active
    ids, lp = constrained_decode(replay_step(planned, tok.vocab_size, extra), 1, tok.vocab_size, 7, constraints=c)
    check_grammar(ids, 7)
    got = ids[0].tolist()
    want = list(planned)
    want[1 + 5 * 1 + 1] = cell((8, 2))  # B's start onto A's end
    want[1 + 5 * 2 + 4] = cell((2, 2))  # C's end onto A's start
    want[start_f] = cell((8, 2))  # F's start onto A's end
    want[start_g] = cell((5, 11))  # G's start onto E's end
    assert got == want
    logits = replay_step(planned, tok.vocab_size, extra)(None, start_f - 1)[0]
    assert float(lp[0, start_f]) == pytest.approx(float(torch.log_softmax(logits[4:], 0)[cell((8, 2)) - 4]), abs=1e-5)
    g = tok.decode(ids[0].numpy())
    assert sorted(map(tuple, g.edges.tolist())) == [(0, 1), (0, 5), (2, 0), (4, 6)]
    # off (None), the same logits decode the planned sequence, and no edge is found
    free, _ = constrained_decode(replay_step(planned, tok.vocab_size, extra), 1, tok.vocab_size, 7)
    assert free[0].tolist() == planned and not len(tok.decode(free[0].numpy()).edges)
    with pytest.raises(ValueError, match="snap_radius"):
        LaneConstraints(tok, snap_radius=-1)


def test_snap_property_on_random_decodes():
    """Random-logit decodes with snapping: the grammar holds, and no lane's start (end) lies within the radius of an
    earlier endpoint of its row (other than its own start) without lying on one."""
    tok = LaneTokenizer(BEVGrid(n_bins_x=12, n_bins_y=12), max_lanes=10)
    rad = 2
    c = LaneConstraints(tok, snap_radius=rad)
    b = 64
    ids, _ = constrained_decode(
        random_step(b, tok.vocab_size, torch.Generator().manual_seed(3), torch.full((b,), 3.0)), b, tok.vocab_size,
        tok.max_lanes, constraints=c,
    )  # fmt: skip
    check_grammar(ids, tok.max_lanes)
    snapped = 0
    for row in ids.numpy():
        tokens, _ = tok.parse(row)
        q = np.stack(np.divmod(tokens - 4, tok.bev.n_bins_x)[::-1], -1)  # (M, 4, [qx, qy])
        for j in range(1, len(q)):
            earlier = q[:j][:, [0, 3]].reshape(-1, 2)
            for slot, exclude in ((0, None), (3, q[j, 0])):
                targets = earlier if exclude is None else earlier[(earlier != exclude).any(1)]
                near = np.abs(targets - q[j, slot]).max(1) <= rad
                if near.any():
                    assert (targets == q[j, slot]).all(1).any()
                    snapped += 1
    assert snapped > 50  # the rule did bind
