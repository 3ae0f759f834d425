"""Scene encoder shape contract, grid, null-condition path."""

import pytest
import torch

from topogpt.config import ModelConfig
from topogpt.models import SceneEncoder


@pytest.fixture
def cfg():
    return ModelConfig.from_name("topogpt-debug")


def test_shapes_and_grid(cfg):
    enc = SceneEncoder(cfg)
    x, grid = enc(torch.randn(3, 2, 160, 256))
    assert grid == (10, 16)
    assert x.shape == (3, 160, cfg.n_embd)
    # LayerNorm output: zero mean, unit variance per token (weight 1, bias 0 at init)
    assert torch.allclose(x.mean(-1), torch.zeros(3, 160), atol=1e-5)


def test_other_raster_size_and_stride():
    cfg = ModelConfig.from_name("topogpt-debug", raster_size=(64, 96), encoder_channels=(8, 8, 8))
    x, grid = SceneEncoder(cfg)(torch.randn(2, 2, 64, 96))
    assert grid == (8, 12) and x.shape == (2, 96, cfg.n_embd)


def test_token_order_is_row_major(cfg):
    """Feature-map cell (i, j) becomes token i * cols + j (what M-RoPE's (h=i, w=j) assumes)."""
    enc = SceneEncoder(cfg).eval()
    r = torch.randn(1, 2, 160, 256)
    x, (rows, cols) = enc(r)
    f = enc.cnn(r)  # (1, C, rows, cols)
    for i, j in [(0, 0), (3, 5), (9, 15), (9, 0)]:
        ref = enc.norm(enc.proj(f[0, :, i, j]))
        assert torch.allclose(x[0, i * cols + j], ref, atol=1e-5)


def test_null_condition_uses_learned_tokens(cfg):
    enc = SceneEncoder(cfg)
    r = torch.randn(3, 2, 160, 256)
    x, _ = enc(r, torch.tensor([False, True, False]))
    ref, _ = enc(r)
    assert torch.equal(x[1], enc.null_tokens)
    assert torch.allclose(x[0], ref[0]) and torch.allclose(x[2], ref[2])
    (x[1].sum()).backward()
    assert enc.null_tokens.grad is not None and enc.null_tokens.grad.abs().sum() > 0
    assert torch.equal(enc.null(2)[0][0], enc.null_tokens)


def test_bad_inputs_raise(cfg):
    enc = SceneEncoder(cfg)
    with pytest.raises(ValueError, match="raster must be"):
        enc(torch.randn(1, 3, 160, 256))
    with pytest.raises(ValueError, match="null_condition"):
        enc(torch.randn(2, 2, 160, 256), torch.tensor([True]))


def test_first_stage_reads_the_raster_channels_only(cfg):
    """The CoordConv option (`encoder_coords`) is gone: the first conv takes the raster's channels alone."""
    enc = SceneEncoder(cfg)
    assert enc.cnn[0].conv1.in_channels == cfg.raster_channels == 2
    with pytest.raises(TypeError, match="encoder_coords"):
        ModelConfig.from_name("topogpt-debug", encoder_coords=True)
