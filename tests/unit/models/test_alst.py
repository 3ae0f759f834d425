"""ALST: M-RoPE position ids, KV cache == full recompute, cache kept out of checkpoints, shape contracts; the
point-heads variant (`ALSTWithPointHeads`): its four point-token terms, its pointer cells, decoding with its context."""

import math

import pytest
import torch

from topogpt.config import ModelConfig
from topogpt.data.scene.bev import BEVGrid
from topogpt.generate import generate
from topogpt.models import ALST, SceneEncoder, apply_rope, build_mrope_cache, build_position_ids
from topogpt.models.point_heads import ALSTWithPointHeads, PointHeadsConfig

POINT_ATTRS = ("pointer", "scene_point", "wte_x", "wte_y", "head_xy", "bev", "_cells")


def tiny(**kw) -> ModelConfig:
    return ModelConfig.from_name("topogpt-debug", **kw)


def with_point_heads(cfg: ModelConfig, pointer_dim: int = 32) -> ALSTWithPointHeads:
    """The variant on the paper's 64 x 64 point grid (the debug preset's vocabulary and raster)."""
    return ALSTWithPointHeads(cfg, PointHeadsConfig(pointer_dim=pointer_dim), BEVGrid(n_bins_x=64, n_bins_y=64))


def build(cfg: ModelConfig, pointer_dim: int | None) -> ALST:
    """The paper's ALST (pointer_dim None) or the point-heads variant."""
    return ALST(cfg) if pointer_dim is None else with_point_heads(cfg, pointer_dim)


# ---------------------------------------------------------------------------- M-RoPE ids
def test_position_ids_hand_computed():
    """Grid 2 x 3 (rows x cols) then 3 lane tokens: lane ids start at max(rows, cols) = 3."""
    pos = build_position_ids((2, 3), 3)
    expected = torch.tensor(
        [
            # scene (0,0) (0,1) (0,2) (1,0) (1,1) (1,2) | lane k=0 1 2
            [0, 0, 0, 0, 0, 0, 3, 4, 5],  # t
            [0, 0, 0, 1, 1, 1, 3, 4, 5],  # h = row
            [0, 1, 2, 0, 1, 2, 3, 4, 5],  # w = col
        ]
    )
    assert torch.equal(pos, expected)
    # a decode step at lane index 7 alone
    assert torch.equal(build_position_ids((2, 3), 1, lane_start=7, include_scene=False), torch.tensor([[10]] * 3))


def test_position_ids_default_grid():
    pos = build_position_ids((10, 16), 5)
    assert pos.shape == (3, 165)
    scene = pos[:, :160]
    assert int(scene[1].max()) == 9 and int(scene[2].max()) == 15 and int(scene[0].abs().max()) == 0
    assert scene[1:].abs().sum() > 0  # the scene prefix has non-zero positions
    assert torch.equal(scene[1:, 16 * 4 + 7], torch.tensor([4, 7]))  # token (4, 7)
    assert pos[:, 160:].tolist() == [[16, 17, 18, 19, 20]] * 3


def test_mrope_sections_select_axes():
    """Pairs [0, s_t) rotate by t, the next s_h by h, the rest by w; lane tokens reduce to 1-D RoPE."""
    hs, section = 16, (2, 3, 3)
    pos = torch.tensor([[0], [5], [9]])  # one scene token at t=0, h=5, w=9
    cos, sin = build_mrope_cache(pos, hs, section)
    inv = 10000.0 ** (-torch.arange(8) * 2 / hs)
    axis_pos = torch.tensor([0, 0, 5, 5, 5, 9, 9, 9], dtype=torch.float32)
    assert torch.allclose(cos[0, :8], torch.cos(axis_pos * inv)) and torch.allclose(cos[0, 8:], cos[0, :8])
    assert torch.allclose(sin[0, :8], torch.sin(axis_pos * inv))
    lane = torch.full((3, 1), 21)
    cos_l, _ = build_mrope_cache(lane, hs, section)
    assert torch.allclose(cos_l[0, :8], torch.cos(21 * inv))


def test_rope_is_relative_for_lane_tokens():
    """q.k after rotation depends only on the position difference (1-D RoPE on the lane axis)."""
    hs = 16
    q, k = torch.randn(1, 1, 1, hs), torch.randn(1, 1, 1, hs)

    def dot(pq, pk):
        cq, sq = build_mrope_cache(torch.full((3, 1), pq), hs, (2, 3, 3))
        ck, sk = build_mrope_cache(torch.full((3, 1), pk), hs, (2, 3, 3))
        return float((apply_rope(q, cq, sq) * apply_rope(k, ck, sk)).sum())

    assert math.isclose(dot(20, 17), dot(40, 37), rel_tol=1e-4)


def test_scene_positions_change_the_output():
    """Permuting the scene tokens changes the logits (the 2-D positions are used)."""
    cfg = tiny(init_std=0.3)  # sharp attention, so positional effects are large
    m = ALST(cfg).eval()
    prefix = torch.randn(1, cfg.n_scene_tokens, cfg.n_embd)
    tokens = torch.tensor([[1, 2, 100, 200]])
    perm = torch.randperm(cfg.n_scene_tokens)
    with torch.no_grad():
        a, b = m(prefix, tokens, cfg.scene_grid), m(prefix[:, perm], tokens, cfg.scene_grid)
    assert (a - b).abs().max() > 1e-2


# ---------------------------------------------------------------------------- KV cache
@pytest.mark.parametrize(
    ("kw", "pointer_dim"),
    [
        ({}, None),
        (dict(n_query_groups=1), None),
        ({}, 8),
        (dict(n_query_groups=1), 32),
        (dict(attention_kernel="math"), None),
    ],
    ids=["mha", "gqa", "point-heads", "point-heads-gqa", "math-kernel"],
)
def test_kv_cache_matches_full_recompute(kw, pointer_dim):
    """The paper's ALST and the point-heads variant (whose prefill / decode_step take its `condition`)."""
    torch.set_default_dtype(torch.float32)
    cfg = tiny(**kw)
    enc, m = SceneEncoder(cfg).eval(), build(cfg, pointer_dim).eval()
    b, t = 3, 27
    with torch.no_grad():
        prefix, grid = enc(torch.randn(b, 2, 160, 256))
        tokens = torch.randint(4, cfg.vocab_size, (b, t))
        tokens[:, 0] = 1
        full = m(prefix, tokens, grid)  # (B, T, V); forward computes the context itself
        context = m.condition(prefix, grid)
        assert (context is None) == (pointer_dim is None)
        m.set_kv_cache(b)
        steps = [m.prefill(prefix, tokens[:, :1], grid, context=context)]
        steps += [m.decode_step(tokens[:, k], k, grid, context=context) for k in range(1, t)]
        cached = torch.stack(steps, dim=1)
        # a multi-token chunk after the prefill takes the masked path
        m.set_kv_cache(b)
        m.prefill(prefix, tokens[:, :5], grid, context=context)
        chunk = m.decode_step(tokens[:, 5:9], 5, grid, context=context)
    assert cached.shape == full.shape == (b, t, cfg.vocab_size)
    assert torch.allclose(cached, full, atol=1e-5), float((cached - full).abs().max())
    assert torch.allclose(chunk, full[:, 8], atol=1e-5)


@pytest.mark.parametrize("pointer_dim", [None, 8], ids=["paper", "point-heads"])
def test_cached_and_uncached_generation_give_same_tokens(pointer_dim):
    cfg = tiny(n_query_groups=1)
    enc, m = SceneEncoder(cfg).eval(), build(cfg, pointer_dim).eval()
    with torch.no_grad():
        prefix, grid = enc(torch.randn(2, 2, 160, 256))
    a = generate(m, prefix, grid, max_lanes=4)
    b = generate(m, prefix, grid, max_lanes=4, use_cache=False)
    assert torch.equal(a.ids, b.ids)
    assert torch.allclose(a.logprobs, b.logprobs, atol=1e-5)
    assert 2 < a.ids.shape[1] <= 2 + 5 * 4 and (a.ids == 3).any(dim=1).all()


def test_kv_cache_not_in_state_dict():
    cfg = tiny()
    m = ALST(cfg)
    keys_before = set(m.state_dict())
    m.set_kv_cache(2)
    assert set(m.state_dict()) == keys_before
    assert not any(k.endswith((".k", ".v")) for k in m.state_dict())
    assert m.blocks[0].attn.kv_cache.k.shape == (2, cfg.n_query_groups, cfg.max_seq_length, cfg.head_size)
    m.clear_kv_cache()
    assert m.blocks[0].attn.kv_cache is None


def test_prefill_returns_last_position_only():
    cfg = tiny()
    m = ALST(cfg).eval()
    prefix = torch.randn(2, cfg.n_scene_tokens, cfg.n_embd)
    m.set_kv_cache(2)
    with torch.no_grad():
        last = m.prefill(prefix, torch.tensor([[1, 2, 50], [1, 2, 60]]), cfg.scene_grid)
    assert last.shape == (2, cfg.vocab_size)


def test_shape_errors():
    cfg = tiny()
    m = ALST(cfg)
    prefix = torch.randn(2, cfg.n_scene_tokens, cfg.n_embd)
    with pytest.raises(ValueError, match="prefix must be"):
        m(prefix[:, :10], torch.ones(2, 3, dtype=torch.long), cfg.scene_grid)
    with pytest.raises(ValueError, match="tokens must be"):
        m(prefix, torch.ones(3, 3, dtype=torch.long), cfg.scene_grid)
    with pytest.raises(ValueError, match="block_size"):
        m(prefix, torch.ones(2, cfg.block_size + 1, dtype=torch.long), cfg.scene_grid)
    with pytest.raises(RuntimeError, match="set_kv_cache"):
        m.prefill(prefix, torch.ones(2, 1, dtype=torch.long), cfg.scene_grid)


def test_training_forward_backward():
    cfg = tiny(dropout=0.1)
    enc, m = SceneEncoder(cfg), ALST(cfg)
    prefix, grid = enc(torch.randn(2, 2, 160, 256))
    logits = m(prefix, torch.randint(0, cfg.vocab_size, (2, 12)), grid)
    assert logits.shape == (2, 12, cfg.vocab_size)
    logits.logsumexp(-1).mean().backward()
    assert all(p.grad is not None for p in enc.cnn.parameters())
    assert m.wte.weight.grad is not None


def test_attention_kernels_agree():
    """The kernel choice changes float rounding only: same logits and gradients as PyTorch's own choice."""
    torch.set_default_dtype(torch.float32)
    cfg = tiny(n_query_groups=2)
    enc, auto = SceneEncoder(cfg), ALST(cfg)
    math_ = ALST(cfg.replace(attention_kernel="math"))
    math_.load_state_dict(auto.state_dict())
    with torch.no_grad():
        prefix, grid = enc(torch.randn(2, 2, 160, 256))
    tokens = torch.randint(4, cfg.vocab_size, (2, 12))
    a, b = auto(prefix, tokens, grid), math_(prefix, tokens, grid)
    assert torch.allclose(a, b, atol=1e-5), float((a - b).abs().max())
    a.logsumexp(-1).mean().backward()
    b.logsumexp(-1).mean().backward()
    wa, wb = auto.blocks[0].attn.qkv.weight.grad, math_.blocks[0].attn.qkv.weight.grad
    assert torch.allclose(wa, wb, atol=1e-6)
    with pytest.raises(ValueError, match="attention_kernel='fastest'; choose one of"):
        tiny(attention_kernel="fastest")
    # the option reaches the kernel: cuDNN attention cannot run on the CPU
    cudnn = ALST(cfg.replace(attention_kernel="cudnn"))
    with pytest.raises(RuntimeError, match="No viable backend"):
        cudnn(prefix, tokens, grid)


# ---------------------------------------------------------------------------- the paper's model vs the variant
def test_paper_alst_has_no_point_terms():
    """The paper's ALST is only the paper's: no point heads, no point grid, no condition, no decode state."""
    cfg = tiny()
    m = ALST(cfg)
    for name in POINT_ATTRS:
        assert not hasattr(m, name), name
    prefix = torch.randn(2, cfg.n_scene_tokens, cfg.n_embd)
    assert m.condition(prefix, cfg.scene_grid) is None
    tokens = torch.tensor([[1, 2, 4 + 7 * 64 + 5, 3, 0]])
    torch.testing.assert_close(m.embed(tokens), m.wte.weight[tokens])
    names = {n.split(".")[0] for n, _ in m.named_parameters()}
    assert names == {"wte", "blocks", "norm_f", "lm_head"}
    variant = with_point_heads(cfg)
    for name in ("pointer", "wte_x", "wte_y", "head_xy"):  # the variant always has all four terms
        assert hasattr(variant, name), name
    assert not hasattr(variant, "_cells")  # and keeps no decode state either


def point_token(qx: int, qy: int) -> int:
    return 4 + qy * 64 + qx


def expected_embedding(m: ALSTWithPointHeads, token: int, cells: torch.Tensor) -> torch.Tensor:
    """What `embed` gives point `token` of one row with pointer `cells` (C, dp): all four terms present."""
    cell = token - 4
    qx, qy = cell % 64, cell // 64
    return m.wte.weight[token] + m.wte_x.weight[qx] + m.wte_y.weight[qy] + m.pointer.embed(cells[cell])


def expected_point_logits(m: ALSTWithPointHeads, h: torch.Tensor, cells: torch.Tensor, token: int) -> dict:
    """The terms of point `token`'s logit from (B, L, D) states h, by hand from the module's submodules."""
    cell = token - 4
    qx, qy = cell % 64, cell // 64
    hn = m.norm_f(h)
    ax = m.head_xy(hn)
    return {
        "plain": m.lm_head(hn)[..., token],
        "axes": ax[..., qx] + ax[..., 64 + qy],
        "pointer": (m.pointer.query(hn) * cells[:, None, cell]).sum(-1) / math.sqrt(m.pointer.dim),
    }


def test_point_axis_embedding_adds_row_and_column():
    """Point token (qx, qy) gets wte + wte_x[qx] + wte_y[qy] (+ its pointer cell's embedding, the variant's
    fourth term); special tokens only their own row."""
    cfg = tiny()
    m = with_point_heads(cfg)
    qx, qy = 5, 7
    tokens = torch.tensor([[1, 2, point_token(qx, qy), 3, 0]])
    cells = m.condition(torch.randn(1, cfg.n_scene_tokens, cfg.n_embd), cfg.scene_grid).detach()
    x = m.embed(tokens, cells)[0]
    expected = expected_embedding(m, int(tokens[0, 2]), cells[0])
    torch.testing.assert_close(x[2], expected)
    # the row and column terms are there and matter: without either, the embedding differs
    assert not torch.allclose(x[2], expected - m.wte_x.weight[qx], atol=1e-4)
    assert not torch.allclose(x[2], expected - m.wte_y.weight[qy], atol=1e-4)
    for i in (0, 1, 3, 4):
        torch.testing.assert_close(x[i], m.wte.weight[tokens[0, i]])
    x.sum().backward()  # the shared tables learn from every point token of their row / column
    assert m.wte_x.weight.grad[qx].abs().sum() > 0 and m.wte_x.weight.grad[qx + 1].abs().sum() == 0
    assert m.wte_y.weight.grad[qy].abs().sum() > 0 and m.wte_y.weight.grad[qy + 1].abs().sum() == 0


def test_point_axis_head_adds_row_and_column_logits():
    """Point token (qx, qy)'s logit gains head_xy's column qx and row qy logits (+ the pointer logit, the
    variant's other head term); special tokens untouched."""
    cfg = tiny()
    m = with_point_heads(cfg).eval()
    cells = m.condition(torch.randn(2, cfg.n_scene_tokens, cfg.n_embd), cfg.scene_grid)
    h = torch.randn(2, 3, cfg.n_embd)
    logits = m.head(h, cells)
    hn = m.norm_f(h)
    plain = m.lm_head(hn)[..., : cfg.vocab_size]
    tok = point_token(9, 50)
    terms = expected_point_logits(m, h, cells, tok)
    torch.testing.assert_close(terms["plain"], plain[..., tok])
    torch.testing.assert_close(logits[..., tok], terms["plain"] + terms["axes"] + terms["pointer"])
    assert not torch.allclose(logits[..., tok], terms["plain"] + terms["pointer"], atol=1e-4)  # the axes matter
    torch.testing.assert_close(logits[..., :4], plain[..., :4])  # special tokens untouched
    assert logits.shape == (2, 3, cfg.vocab_size)


def test_scene_point_cells_follow_the_prefix_token_that_covers_them():
    """A cell's feature comes from the scene token whose patch holds the cell's centre (bilinear within
    the fine map only): changing one scene token moves the features of its own cells alone."""
    cfg = tiny()  # scene grid 10 x 16 (stride 16)
    m = with_point_heads(cfg).eval()
    rows, cols = cfg.scene_grid
    prefix = torch.randn(1, rows * cols, cfg.n_embd)
    i, j = 4, 7
    bumped = prefix.clone()
    bumped[0, i * cols + j] += 1.0
    with torch.no_grad():
        a = m.pointer.cells(prefix, cfg.scene_grid).view(64, 64, -1)  # (qy, qx, dp)
        b = m.pointer.cells(bumped, cfg.scene_grid).view(64, 64, -1)
        torch.testing.assert_close(m.condition(prefix, cfg.scene_grid).view(64, 64, -1), a)  # the variant's context
    changed = (a - b).abs().amax(-1) > 1e-6  # (64, 64)
    # bin centres as fractions of the range: (q + 0.5) / 63; token patch i covers rows [i / rows, (i + 1) / rows)
    frac = ((torch.arange(64) + 0.5) / 63).clamp(max=1.0)
    inside_y = (frac >= i / rows) & (frac < (i + 1) / rows)
    inside_x = (frac >= j / cols) & (frac < (j + 1) / cols)
    core = inside_y[:, None] & inside_x[None]
    assert changed[core].all()  # every cell inside the patch follows its token
    ys, xs = changed.nonzero(as_tuple=True)  # and changes stay within one fine cell of the patch
    sub_y, sub_x = 1 / (rows * m.pointer.sub[0]), 1 / (cols * m.pointer.sub[1])
    assert (frac[ys] > i / rows - sub_y).all() and (frac[ys] < (i + 1) / rows + sub_y).all()
    assert (frac[xs] > j / cols - sub_x).all() and (frac[xs] < (j + 1) / cols + sub_x).all()


def test_scene_point_cells_sample_at_the_tokenizer_bin_centres():
    """With an exact linear ramp as the fine map (row / column index of each sub-cell), the sampled value of
    bin q is the fine-map coordinate of the tokenizer's bin centre (q + 0.5) / (n - 1) (clamped to the range):
    catches a wrong centre formula, align_corners, or an x / y swap."""
    cfg = tiny()
    head = with_point_heads(cfg, pointer_dim=2).pointer
    rows, cols = cfg.scene_grid
    sy, sx = head.sub
    d = cfg.n_embd
    prefix = torch.zeros(1, rows * cols, d)
    i, j = torch.meshgrid(torch.arange(rows), torch.arange(cols), indexing="ij")
    prefix[0, :, 0], prefix[0, :, 1], prefix[0, :, 2] = i.flatten().float(), j.flatten().float(), 1.0
    w = torch.zeros(sy, sx, 2, d)
    s, t = torch.meshgrid(torch.arange(sy), torch.arange(sx), indexing="ij")
    w[..., 0, 0], w[..., 0, 2] = sy, s.float()  # channel 0 = fine row i * sy + s
    w[..., 1, 1], w[..., 1, 2] = sx, t.float()  # channel 1 = fine column j * sx + t
    with torch.no_grad():
        head.expand.weight.copy_(w.reshape(-1, d))
        head.expand.bias.zero_()
        cells = head.cells(prefix, cfg.scene_grid).view(64, 64, 2)  # (qy, qx, [row, col])

    def expected(n: int, size: int) -> torch.Tensor:
        v = ((torch.arange(n) + 0.5) / (n - 1)).clamp(max=1.0)  # BEVGrid.dequantize, as a fraction
        return (v * size - 0.5).clamp(0, size - 1)  # align_corners=False, border padding

    torch.testing.assert_close(cells[..., 0], expected(64, rows * sy)[:, None].expand(64, 64), atol=1e-4, rtol=0)
    torch.testing.assert_close(cells[..., 1], expected(64, cols * sx)[None].expand(64, 64), atol=1e-4, rtol=0)


def test_scene_point_head_adds_pointer_logits_and_embeddings():
    cfg = tiny()
    m = with_point_heads(cfg, pointer_dim=8).eval()
    rows, cols = cfg.scene_grid
    prefix = torch.randn(2, rows * cols, cfg.n_embd)
    cells = m.pointer.cells(prefix, cfg.scene_grid)  # (B, 4096, dp)
    assert cells.shape == (2, 64 * 64, 8)
    torch.testing.assert_close(m.condition(prefix, cfg.scene_grid), cells)
    h = torch.randn(2, 3, cfg.n_embd)
    logits = m.head(h, cells)
    plain = m.lm_head(m.norm_f(h))[..., : cfg.vocab_size]
    qx, qy = 9, 50
    tok = point_token(qx, qy)
    terms = expected_point_logits(m, h, cells, tok)
    torch.testing.assert_close(m.pointer.logits(m.norm_f(h), cells)[..., qy * 64 + qx], terms["pointer"])
    torch.testing.assert_close(logits[..., tok], terms["plain"] + terms["axes"] + terms["pointer"])
    assert not torch.allclose(logits[..., tok], terms["plain"] + terms["axes"], atol=1e-4)  # the pointer matters
    torch.testing.assert_close(logits[..., :4], plain[..., :4])
    select = torch.tensor([[True, False, True], [False, False, True]])  # the head at the selected positions only
    torch.testing.assert_close(m.head(h, cells, select), logits[select])
    tokens = torch.tensor([[1, 2, tok, 3], [1, 2, 4, 0]])
    x = m.embed(tokens, cells)
    torch.testing.assert_close(x[0, 2], expected_embedding(m, tok, cells[0]))
    torch.testing.assert_close(x[1, 2], expected_embedding(m, 4, cells[1]))
    assert not torch.allclose(x[0, 2], expected_embedding(m, tok, cells[0]) - m.pointer.embed(cells[0, tok - 4]))
    torch.testing.assert_close(x[:, [0, 1, 3]], m.wte.weight[tokens[:, [0, 1, 3]]])
    # the prefix gets gradient through the pointer logits, so the encoder learns to be pointed at
    prefix.requires_grad_(True)
    out = m(prefix, tokens, cfg.scene_grid)
    out[..., tok].sum().backward()
    assert prefix.grad.abs().sum() > 0
    prefix.grad = None  # and through the head alone (no attention in the path)
    m.head(h, m.condition(prefix, cfg.scene_grid))[..., tok].sum().backward()
    assert prefix.grad.abs().sum() > 0


def test_point_heads_decode_needs_the_context():
    """The variant keeps no state: prefill / decode_step without `context=alst.condition(prefix, grid)` raise."""
    cfg = tiny()
    m = with_point_heads(cfg).eval()
    m.set_kv_cache(1)
    with pytest.raises(RuntimeError, match=r"context=alst.condition\(prefix, grid\)"):
        m.decode_step(torch.tensor([2]), 1, cfg.scene_grid)
    prefix = torch.randn(1, cfg.n_scene_tokens, cfg.n_embd)
    with pytest.raises(RuntimeError, match=r"context=alst.condition\(prefix, grid\)"):
        m.prefill(prefix, torch.tensor([[1]]), cfg.scene_grid)
    with pytest.raises(ValueError, match="scene_grid"):
        m.pointer.cells(prefix[:, :40], (5, 8))
    context = m.condition(prefix, cfg.scene_grid)
    m.prefill(prefix, torch.tensor([[1]]), cfg.scene_grid, context=context)
    with pytest.raises(ValueError, match="context of batch 1 for 2 sequences"):
        m.decode_step(torch.tensor([2, 2]), 1, cfg.scene_grid, context=context)
    m.set_kv_cache(1)  # the model holds no cells of the previous prompt: the caller passes them on every call
    with pytest.raises(RuntimeError, match=r"context=alst.condition\(prefix, grid\)"):
        m.decode_step(torch.tensor([2]), 1, cfg.scene_grid)
    assert m.decode_step(torch.tensor([2]), 1, cfg.scene_grid, context=context).shape == (1, cfg.vocab_size)
