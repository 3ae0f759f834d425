"""ModelConfig derivations, validation and the preset registry (parameter counts vs the paper); the point-heads
variant's settings and their validation."""

import pytest

from topogpt.config import PAPER_PARAMETERS, ModelConfig, name_to_config
from topogpt.data.scene.bev import PAPER_BEV, BEVGrid
from topogpt.models import count_parameters
from topogpt.models.point_heads import ALSTWithPointHeads, PointHeadsConfig


@pytest.mark.parametrize("name", ["topogpt-s", "topogpt-m", "topogpt-l"])
def test_paper_presets_within_5_percent(name):
    n = count_parameters(ModelConfig.from_name(name))["total"]
    target = PAPER_PARAMETERS[name]
    assert abs(n / target - 1) < 0.05, f"{name}: {n / 1e6:.2f} M vs paper {target / 1e6:.1f} M"


@pytest.mark.parametrize("point_heads", [None, PointHeadsConfig(pointer_dim=8)], ids=["paper", "point-heads"])
def test_count_parameters_matches_real_modules(point_heads):
    from topogpt.models import ALST, SceneEncoder

    cfg = ModelConfig.from_name("topogpt-debug")
    counted = count_parameters(cfg, point_heads, PAPER_BEV)
    alst = ALST(cfg) if point_heads is None else ALSTWithPointHeads(cfg, point_heads, PAPER_BEV)
    real = sum(p.numel() for m in (SceneEncoder(cfg), alst) for p in m.parameters())
    assert counted["total"] == real
    assert counted["embeddings"] == 2 * cfg.padded_vocab_size * cfg.n_embd


def test_derived_fields():
    cfg = ModelConfig(vocab_size=4100, n_embd=512, n_head=8, raster_size=(160, 256), encoder_channels=(8, 8, 8, 8))
    assert cfg.padded_vocab_size == 4160 and cfg.padded_vocab_size % 64 == 0
    assert cfg.head_size == 64 and cfg.n_query_groups == 8
    assert cfg.mrope_section == (8, 12, 12)  # 1/4 : 3/8 : 3/8 of 32 rotary pairs
    assert cfg.encoder_stride == 16 and cfg.scene_grid == (10, 16) and cfg.n_scene_tokens == 160
    assert cfg.intermediate_size % 64 == 0 and cfg.intermediate_size >= 8 * 512 / 3
    assert cfg.max_seq_length == 160 + cfg.block_size


def test_from_name_overrides_and_roundtrip():
    cfg = ModelConfig.from_name("topogpt-s", n_query_groups=2, vocab_size=1028)
    assert cfg.n_layer == name_to_config["topogpt-s"]["n_layer"] and cfg.n_query_groups == 2
    assert cfg.padded_vocab_size == 1088
    again = ModelConfig(**cfg.to_dict())
    assert again == cfg
    wider = cfg.replace(n_embd=1024, n_head=8, intermediate_size=None)
    assert wider.head_size == 128 and wider.mrope_section == (16, 24, 24)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(n_embd=60, n_head=8), "not divisible by n_head"),
        (dict(n_head=4, n_query_groups=3), "n_query_groups"),
        (dict(raster_size=(150, 256)), "not divisible by the encoder stride"),
        (dict(vocab_size=3), "special tokens"),
        (dict(mrope_section=(1, 1, 1)), "mrope_section"),
    ],
)
def test_invalid_configs_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ModelConfig(**kwargs)


def test_invalid_point_heads_raise():
    """The point grid is the BEV grid's, and it must give the config's vocabulary; the pointer needs a width."""
    with pytest.raises(ValueError, match="pointer_dim must be >= 1"):
        PointHeadsConfig(pointer_dim=0)
    cfg = ModelConfig.from_name("topogpt-debug")  # vocab_size 4100: 64 x 64 bins
    with pytest.raises(ValueError, match="64 x 32 bins give vocab_size 2052, the config has vocab_size=4100"):
        ALSTWithPointHeads(cfg, PointHeadsConfig(), BEVGrid(n_bins_x=64, n_bins_y=32))
    with pytest.raises(TypeError, match="point_grid"):  # the paper's config has no point options any more
        ModelConfig(point_grid=(64, 64))


def test_unknown_preset():
    with pytest.raises(ValueError, match="unknown model preset"):
        ModelConfig.from_name("topogpt-xxl")
