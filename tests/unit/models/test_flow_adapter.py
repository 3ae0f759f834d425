"""Flow adapter: identity at init, the F = 0 ablation (the DiT used directly), gradients through the unroll,
determinism, flow loss, a tiny overfit, activation checkpointing, embeddings and shape contracts."""

import math

import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F

from topogpt.models.flow_adapter import (
    FlowAdapter,
    FlowAdapterConfig,
    sincos_2d,
    timestep_embedding,
    token_cosine,
)

GRID = (2, 3)
N = GRID[0] * GRID[1]
D = 16


def make(**overrides) -> FlowAdapter:
    cfg = FlowAdapterConfig(**{"width": D, "depth": 2, "heads": 2, "steps": 3, **overrides})
    return FlowAdapter(cfg, GRID)


def perturb(model: FlowAdapter, std: float = 0.05) -> FlowAdapter:
    """Move the zero-initialised layers (every adaLN output and the final linear) off zero, as training would."""
    with torch.no_grad():
        lins = [blk.adaLN_modulation[-1] for blk in model.blocks]
        lins += [model.final_layer.adaLN_modulation[-1], model.final_layer.linear]
        for lin in lins:
            nn.init.normal_(lin.weight, std=std)
            nn.init.normal_(lin.bias, std=std)
    return model


def pair(b: int = 2) -> tuple[torch.Tensor, torch.Tensor]:
    return torch.randn(b, N, D), torch.randn(b, N, D)


# ---------------------------------------------------------------------------- init and identity
def test_zero_velocity_and_identity_unroll_at_init():
    m = make()
    x0, _ = pair()
    for t in (0.0, 0.37, 1.0):
        assert torch.equal(m.velocity(x0, torch.full((2,), t)), torch.zeros_like(x0))
    assert torch.equal(m.unroll(x0), x0)
    assert torch.equal(m(x0), x0)


def test_steps_zero_is_the_dits_output_used_directly():
    """The paper's "without flow" (Table 4) and N_flow = 0 (Table 5): the DiT runs once on x0, at t = 0, and its
    output is X_bev (no Euler step, no residual); every DiT parameter gets a gradient."""
    m = perturb(make(steps=0))
    x0, x1 = pair()
    want = m.velocity(x0, torch.zeros(2))
    assert torch.equal(m(x0), want) and torch.equal(m.direct(x0), want)
    assert not torch.allclose(want, x0) and not torch.allclose(want, x0 + want)
    m3 = make(steps=3)
    m3.load_state_dict(m.state_dict())
    assert torch.equal(m3(x0, steps=0), want)  # steps given per call select the same mapping
    assert torch.equal(make(steps=0)(x0), torch.zeros_like(x0))  # at init: DiT's zeroed final layer
    F.mse_loss(m(x0), x1).backward()
    for name, p in m.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    with pytest.raises(ValueError, match="FlowAdapter.direct"):
        m.unroll(x0, steps=0)


def test_reset_parameters_restores_the_identity():
    m = perturb(make())
    m.reset_parameters()
    x0, _ = pair()
    assert torch.equal(m.unroll(x0), x0)
    assert m.t_embedder.mlp[0].weight.std().item() == pytest.approx(0.02, rel=0.2)


# ---------------------------------------------------------------------------- gradients, determinism
def test_gradients_reach_every_block_and_the_source_through_the_unroll():
    m = perturb(make())
    x0, x1 = pair()
    x0.requires_grad_(True)
    F.mse_loss(m.unroll(x0), x1).backward()
    assert x0.grad is not None and x0.grad.abs().sum() > 0
    for i, blk in enumerate(m.blocks):
        for name, p in blk.named_parameters():
            assert p.grad is not None and p.grad.abs().sum() > 0, f"block {i} {name}"
    for name, p in [*m.t_embedder.named_parameters(), *m.final_layer.named_parameters()]:
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_unroll_is_deterministic_and_matches_a_manual_euler_loop():
    m = perturb(make(steps=4))
    x0, _ = pair()
    a, b = m.unroll(x0), m.unroll(x0)
    assert torch.equal(a, b)
    x = x0
    for k in range(4):
        x = x + 0.25 * m.velocity(x, torch.full((2,), k / 4))
    assert torch.allclose(a, x, atol=1e-6)
    assert not torch.allclose(m.unroll(x0, steps=2), a)


def test_checkpointing_gives_the_same_outputs_and_gradients():
    plain = perturb(make(steps=3))
    ckpt = make(steps=3, checkpoint=True)
    ckpt.load_state_dict(plain.state_dict())
    x0, x1 = pair()
    outs = []
    for m in (plain, ckpt):
        x = x0.clone().requires_grad_(True)
        y = m.unroll(x)
        F.mse_loss(y, x1).backward()
        outs.append((y.detach(), x.grad, [p.grad for p in m.parameters()]))
    (y0, gx0, gp0), (y1, gx1, gp1) = outs
    assert torch.allclose(y0, y1, atol=1e-6)
    assert torch.allclose(gx0, gx1, atol=1e-6)
    for a, b in zip(gp0, gp1, strict=True):
        assert torch.allclose(a, b, atol=1e-6)
    with torch.no_grad():  # no grad: checkpointing is skipped, same values
        assert torch.allclose(ckpt.unroll(x0), y0, atol=1e-6)


# ---------------------------------------------------------------------------- flow loss
def test_flow_loss_at_init_is_the_squared_target_velocity():
    m = make()
    x0, x1 = pair()
    assert torch.allclose(m.flow_loss(x0, x1), (x1 - x0).pow(2).mean())


@pytest.mark.parametrize("sampling", ["logit_normal", "uniform"])
def test_flow_loss_is_finite_backpropagates_and_is_reproducible(sampling):
    m = perturb(make(time_sampling=sampling))
    x0, x1 = pair(4)
    x0.requires_grad_(True)
    loss = m.flow_loss(x0, x1, torch.Generator().manual_seed(3))
    assert loss.ndim == 0 and torch.isfinite(loss)
    loss.backward()
    assert x0.grad.abs().sum() > 0
    assert all(p.grad is not None for p in m.parameters())
    with torch.no_grad():
        again = m.flow_loss(x0, x1, torch.Generator().manual_seed(3))
        other = m.flow_loss(x0, x1, torch.Generator().manual_seed(4))
    assert torch.equal(loss.detach(), again)
    assert not torch.equal(again, other)


@pytest.mark.parametrize("sampling", ["logit_normal", "uniform"])
def test_sample_time_lies_in_the_unit_interval(sampling):
    t = make(time_sampling=sampling).sample_time(2000, generator=torch.Generator().manual_seed(0))
    assert t.shape == (2000,) and t.min() > 0 and t.max() < 1
    assert abs(t.mean().item() - 0.5) < 0.03
    if sampling == "logit_normal":  # concentrated on the middle: less mass near the ends than uniform
        assert ((t < 0.1) | (t > 0.9)).float().mean() < 0.1


@pytest.mark.parametrize("align", [False, True])
def test_tiny_overfit_brings_the_unroll_onto_the_target(align):
    torch.manual_seed(0)
    m = FlowAdapter(FlowAdapterConfig(width=D, depth=1, heads=2, steps=4), GRID)
    x0, x1 = pair()
    before = F.mse_loss(x0, x1).item()
    opt = torch.optim.Adam(m.parameters(), lr=1e-2)
    gen = torch.Generator().manual_seed(0)
    for _ in range(100):
        loss = m.flow_loss(x0, x1, gen)
        if align:
            loss = loss + F.mse_loss(m.unroll(x0), x1)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        y = m.unroll(x0)
    assert F.mse_loss(y, x1).item() * 5 < before
    assert token_cosine(y, x1) > token_cosine(x0, x1) + 0.5


# ---------------------------------------------------------------------------- embeddings, helpers
def test_timestep_embedding_shapes_scaling_and_distinctness():
    t = torch.arange(7) / 6  # the Euler times of F = 6, plus t = 1
    e = timestep_embedding(t, 256)
    assert e.shape == (7, 256) and e.dtype == torch.float32
    assert torch.equal(e[0], torch.cat([torch.ones(128), torch.zeros(128)]))  # t = 0: cos 1, sin 0
    assert torch.cdist(e, e).add(torch.eye(7) * 1e3).min() > 1.0  # all distinct, by a margin
    # x1000: time t here is DiT's integer step 1000 t
    half = torch.exp(-math.log(10000) * torch.arange(128) / 128)
    assert torch.allclose(e[3, :128], torch.cos(500.0 * half), atol=1e-5)
    assert timestep_embedding(t, 7).shape == (7, 7) and torch.equal(timestep_embedding(t, 7)[:, -1], torch.zeros(7))
    with pytest.raises(ValueError, match=r"t must be \(B,\)"):
        timestep_embedding(torch.zeros(2, 1), 8)


def test_sincos_2d_shape_layout_and_distinctness():
    pe = sincos_2d((3, 4), 16)
    assert pe.shape == (12, 16)
    assert torch.cdist(pe, pe).add(torch.eye(12) * 1e3).min() > 0.1
    # row-major: token i * cols + j; the first D/2 channels follow the row, the last D/2 the column
    assert torch.equal(pe[1, :8], pe[0, :8]) and not torch.equal(pe[1, 8:], pe[0, 8:])
    assert torch.equal(pe[4, 8:], pe[0, 8:]) and not torch.equal(pe[4, :8], pe[0, :8])
    assert torch.equal(pe[0], torch.tensor(([0.0] * 4 + [1.0] * 4) * 2))
    with pytest.raises(ValueError, match="multiple of 4"):
        sincos_2d((2, 2), 6)


def test_token_cosine():
    a = torch.randn(2, N, D)
    assert token_cosine(a, a).item() == pytest.approx(1.0, abs=1e-6)
    assert token_cosine(a, -a).item() == pytest.approx(-1.0, abs=1e-6)
    with pytest.raises(ValueError, match="token_cosine"):
        token_cosine(a, a[:, :2])


# ---------------------------------------------------------------------------- validation
def test_token_shape_validation_names_the_argument():
    m = make()
    x0, x1 = pair()
    with pytest.raises(ValueError, match=r"x0 must be \(B, N=2\*3=6, D=16\)"):
        m.unroll(torch.randn(2, N + 1, D))
    with pytest.raises(ValueError, match="x0 must be"):
        m(torch.randn(2, N, D + 4))
    with pytest.raises(ValueError, match="x0 must be"):
        m.flow_loss(torch.randn(N, D), x1)
    with pytest.raises(ValueError, match="x1 must have x0's shape"):
        m.flow_loss(x0, x1[:1])
    with pytest.raises(ValueError, match="x must be"):
        m.velocity(torch.randn(2, N, 8), torch.zeros(2))
    with pytest.raises(ValueError, match=r"t must be \(B=2,\)"):
        m.velocity(x0, torch.zeros(3))
    assert m.velocity(x0, torch.tensor(0.5)).shape == x0.shape  # a scalar t broadcasts
    with pytest.raises(ValueError, match="steps must be"):
        m.unroll(x0, steps=-1)


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"width": 18}, "width must be a positive multiple of 4"),
        ({"width": 16, "heads": 3}, "divisible by heads"),
        ({"heads": 0}, "heads must be"),
        ({"depth": 0}, "depth must be"),
        ({"mlp_ratio": 0.0}, "mlp_ratio"),
        ({"steps": -1}, "steps must be"),
        ({"time_sampling": "normal"}, "time_sampling"),
        ({"checkpoint": 1}, "checkpoint must be a bool"),
    ],
)
def test_config_validation(overrides, match):
    with pytest.raises(ValueError, match=match):
        FlowAdapterConfig(**{"width": D, **overrides})


def test_config_defaults_and_grid_validation():
    cfg = FlowAdapterConfig(width=32)
    assert (cfg.depth, cfg.heads, cfg.mlp_ratio, cfg.steps) == (2, 4, 4.0, 6)
    assert (cfg.time_sampling, cfg.checkpoint, cfg.head_size) == ("logit_normal", False, 8)
    with pytest.raises(ValueError, match="grid must be"):
        FlowAdapter(cfg, (0, 3))
    assert "pos_embed" not in FlowAdapter(cfg, GRID).state_dict()
