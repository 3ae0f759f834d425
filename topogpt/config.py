"""Model-architecture configs and the preset registry (litgpt `config.py` style, without the family sprawl).

`ModelConfig` (alias `ALSTConfig`) holds everything the scene encoder and ALST need; `__post_init__`
derives and validates the rest (head size, padded vocabulary, GQA groups, M-RoPE sections, scene grid).
Defaults are the tiny CPU model; presets live in `name_to_config` and are read by
`ModelConfig.from_name(name, **overrides)`. YAML only overrides fields.

Parameter counts of the presets (`count_parameters`): scene encoder + ALST, token embedding and LM head
included (untied), KV cache excluded (it is not a parameter). The paper gives only the totals
(24.7 M / 45.9 M / 91.3 M); widths and depths below are our choice (LlamaGen-like shapes, SwiGLU width
~8/3 D rounded to a multiple of 64) tuned to land within 2 % of those totals with the default
tokenizer (64 x 64 bins, 4100 ids -> 4160 padded).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any, Literal

from topogpt.types import NUM_SPECIAL

#: `ModelConfig.attention_kernel` values ("auto": PyTorch's own choice).
ATTENTION_KERNELS = ("auto", "math", "flash", "efficient", "cudnn")


def find_multiple(n: int, k: int) -> int:
    """Smallest multiple of k that is >= n."""
    return n if n % k == 0 else n + k - (n % k)


@dataclass
class ModelConfig:
    """Scene encoder + ALST architecture."""

    name: str = "topogpt-tiny"
    """Preset name (informational)."""

    # ---------------------------------------------------------------- vocabulary / sequence
    vocab_size: int = NUM_SPECIAL + 64 * 64
    """Token ids (special + point tokens); link it from the tokenizer."""
    point_grid: tuple[int, int] | None = None
    """(n_bins_x, n_bins_y) of the point tokens (linked from the tokenizer); needed by the point_axis_* and
    point_scene_* options."""
    point_axis_embedding: bool = False
    """Add learned per-column and per-row embeddings to each point token's own embedding, so tokens of
    neighbouring cells share what they learn about their place (off: the paper's plain token table)."""
    point_axis_head: bool = False
    """Add per-column and per-row logits to each point token's own logit (log-linear in the cell's column
    and row), so the head learns where a point lies from 64 + 64 shared rows instead of one row per cell
    (off: the paper's plain head)."""
    point_scene_head: bool = False
    """Scene-aligned point logits: every scene token is expanded (one Linear) into features of the point
    cells it covers, those are sampled at each cell's centre, and a point token's logit gains the dot
    product of the decoder state with its cell's feature. The head reads its conditioning from the
    prefix it is given (scene tokens in pre-training, adapted BEV tokens in fine-tuning), so it keeps the
    paper's interface; it turns "where is a lane in the raster" into a pointer look-up rather than
    something attention must learn to decode from rotary phases (off: the paper's plain head)."""
    point_scene_embedding: bool = False
    """Also add each point token's cell feature (projected to D) to its embedding, so the decoder sees
    what the condition shows where its last point lies (needs point_scene_head)."""
    point_scene_dim: int = 32
    """Width of the cell features of point_scene_head."""
    padding_multiple: int = 64
    """The embedding / LM head rows are padded to a multiple of this."""
    padded_vocab_size: int = field(init=False)
    """Derived: vocab_size rounded up to padding_multiple."""
    block_size: int = 2 + 5 * 120
    """Longest lane-token sequence (tokenizer.max_length); sizes the KV cache with the scene prefix."""

    # ---------------------------------------------------------------- transformer
    n_layer: int = 2
    n_embd: int = 64
    """Width D."""
    n_head: int = 4
    n_query_groups: int | None = None
    """Key/value heads Hkv (GQA); None = n_head (multi-head attention)."""
    head_size: int = field(init=False)
    """Derived: n_embd // n_head."""
    intermediate_size: int | None = None
    """SwiGLU hidden width; None = 8/3 * n_embd rounded up to a multiple of 64."""
    norm_eps: float = 1e-5
    rope_base: float = 10000.0
    mrope_section: tuple[int, int, int] | None = None
    """Rotary pairs per (t, h, w) axis; None = 1/4 : 3/8 : 3/8 of head_size // 2 (Qwen2-VL)."""
    attention_kernel: Literal["auto", "math", "flash", "efficient", "cudnn"] = "auto"
    """`F.scaled_dot_product_attention` backend: "auto" lets PyTorch choose; "math" (softmax of explicit
    matmuls) trains the tiny CPU model 25 % faster than the CPU flash kernel at batch 32 (its backward is
    slow at head size 32); the choice changes float rounding only. A kernel that cannot serve a call fails
    there ("cudnn" needs CUDA; "flash" takes no explicit mask, which chunked cached decoding uses)."""
    dropout: float = 0.0
    bias: bool = False
    init_std: float = 0.02

    # ---------------------------------------------------------------- scene encoder
    raster_channels: int = 2
    raster_size: tuple[int, int] = (160, 256)
    """(Y, X) pixels of the scene raster."""
    encoder_channels: tuple[int, ...] = (16, 32, 64, 64)
    """Channels of each stride-2 CNN stage; the stride is 2 ** len(encoder_channels)."""
    encoder_coords: bool = False
    """Append two coordinate channels (x, y in [-1, 1]) to the raster (CoordConv), so scene tokens carry
    their absolute place in their content, not only in the M-RoPE rotation of attention scores (off: the
    paper's plain encoder)."""
    encoder_stride: int = field(init=False)
    """Derived: 2 ** len(encoder_channels)."""
    scene_grid: tuple[int, int] = field(init=False)
    """Derived: (rows, cols) = raster_size // encoder_stride."""
    n_scene_tokens: int = field(init=False)
    """Derived: rows * cols."""

    def __post_init__(self) -> None:
        where = f"ModelConfig {self.name!r}"
        if self.vocab_size <= NUM_SPECIAL:
            raise ValueError(f"{where}: vocab_size must exceed the {NUM_SPECIAL} special tokens, got {self.vocab_size}")
        self.padded_vocab_size = find_multiple(self.vocab_size, self.padding_multiple)
        if self.point_grid is not None:
            self.point_grid = tuple(int(n) for n in self.point_grid)
            if len(self.point_grid) != 2 or NUM_SPECIAL + self.point_grid[0] * self.point_grid[1] != self.vocab_size:
                raise ValueError(
                    f"{where}: point_grid={self.point_grid} does not match vocab_size={self.vocab_size}"
                    f" ({NUM_SPECIAL} special + n_bins_x * n_bins_y point tokens)"
                )
        elif self.point_axis_embedding or self.point_axis_head or self.point_scene_head:
            raise ValueError(
                f"{where}: point_axis_embedding / point_axis_head / point_scene_head need point_grid"
                " (n_bins_x, n_bins_y)"
            )
        if self.point_scene_embedding and not self.point_scene_head:
            raise ValueError(f"{where}: point_scene_embedding needs point_scene_head")
        if self.point_scene_head and self.point_scene_dim < 1:
            raise ValueError(f"{where}: point_scene_dim must be >= 1, got {self.point_scene_dim}")
        if self.n_embd % self.n_head:
            raise ValueError(f"{where}: n_embd={self.n_embd} is not divisible by n_head={self.n_head}")
        self.head_size = self.n_embd // self.n_head
        if self.head_size % 2:
            raise ValueError(f"{where}: head_size={self.head_size} must be even for rotary embeddings")
        if self.n_query_groups is None:
            self.n_query_groups = self.n_head
        if self.n_head % self.n_query_groups:
            raise ValueError(f"{where}: n_head={self.n_head} not divisible by n_query_groups={self.n_query_groups}")
        if self.intermediate_size is None:
            self.intermediate_size = find_multiple(math.ceil(8 * self.n_embd / 3), 64)
        pairs = self.head_size // 2
        if self.mrope_section is None:
            t = pairs // 4
            h = (pairs - t) // 2
            self.mrope_section = (t, h, pairs - t - h)
        self.mrope_section = tuple(int(s) for s in self.mrope_section)
        if len(self.mrope_section) != 3 or sum(self.mrope_section) != pairs or min(self.mrope_section) < 0:
            raise ValueError(f"{where}: mrope_section={self.mrope_section} must be 3 sizes summing to {pairs}")
        if self.attention_kernel not in ATTENTION_KERNELS:
            raise ValueError(
                f"{where}: attention_kernel={self.attention_kernel!r}; choose one of {sorted(ATTENTION_KERNELS)}"
            )
        self.raster_size = tuple(int(s) for s in self.raster_size)
        self.encoder_channels = tuple(int(c) for c in self.encoder_channels)
        if not self.encoder_channels:
            raise ValueError(f"{where}: encoder_channels must list at least one stage")
        self.encoder_stride = 2 ** len(self.encoder_channels)
        ry, rx = self.raster_size
        if ry % self.encoder_stride or rx % self.encoder_stride:
            raise ValueError(
                f"{where}: raster_size={self.raster_size} is not divisible by the encoder stride {self.encoder_stride}"
            )
        self.scene_grid = (ry // self.encoder_stride, rx // self.encoder_stride)
        self.n_scene_tokens = self.scene_grid[0] * self.scene_grid[1]

    @property
    def max_seq_length(self) -> int:
        """Scene prefix + lane tokens: the KV cache length."""
        return self.n_scene_tokens + self.block_size

    @classmethod
    def from_name(cls, name: str, **overrides: Any) -> ModelConfig:
        """A preset from `name_to_config`, with field overrides (derived fields are recomputed)."""
        if name not in name_to_config:
            raise ValueError(f"unknown model preset {name!r}; known: {sorted(name_to_config)}")
        kwargs = {**name_to_config[name], **overrides}
        return cls(**kwargs)

    def to_dict(self) -> dict[str, Any]:
        """Constructor fields only (derived ones are recomputed on load)."""
        return {f.name: getattr(self, f.name) for f in fields(self) if f.init}

    def replace(self, **changes: Any) -> ModelConfig:
        """A copy with some fields changed; derived fields (and an implied mrope_section) are recomputed."""
        kwargs = self.to_dict()
        if "mrope_section" not in changes and ("n_embd" in changes or "n_head" in changes):
            kwargs["mrope_section"] = None
        kwargs.update(changes)
        return type(self)(**kwargs)


#: The name used in the brief; one class serves both.
ALSTConfig = ModelConfig

#: Preset registry. S / M / L match the paper's totals (see the module docstring for what is counted).
name_to_config: dict[str, dict[str, Any]] = {
    "topogpt-debug": dict(name="topogpt-debug", n_layer=2, n_embd=32, n_head=2, encoder_channels=(8, 16, 32, 32)),
    "topogpt-tiny": dict(name="topogpt-tiny", n_layer=2, n_embd=64, n_head=4, encoder_channels=(16, 32, 64, 64)),
    "topogpt-s": dict(
        name="topogpt-s", n_layer=6, n_embd=512, n_head=8, intermediate_size=1408, encoder_channels=(32, 64, 128, 256)
    ),
    "topogpt-m": dict(
        name="topogpt-m", n_layer=8, n_embd=640, n_head=10, intermediate_size=1728, encoder_channels=(32, 64, 128, 256)
    ),
    "topogpt-l": dict(
        name="topogpt-l", n_layer=12, n_embd=768, n_head=12, intermediate_size=2048, encoder_channels=(32, 64, 128, 256)
    ),
}

#: The paper's parameter counts (TopoGPT section 4, model-size scaling).
PAPER_PARAMETERS: dict[str, float] = {"topogpt-s": 24.7e6, "topogpt-m": 45.9e6, "topogpt-l": 91.3e6}


def print_parameter_counts() -> None:
    """Print every preset's parameter count (and the paper's, where it gives one)."""
    from topogpt.models import count_parameters  # models import this module

    print(f"{'preset':<15} {'encoder':>9} {'ALST':>9} {'(emb+head)':>11} {'total':>9} {'paper':>7} {'diff':>7}")
    for name in name_to_config:
        c = count_parameters(ModelConfig.from_name(name))
        paper = PAPER_PARAMETERS.get(name)
        ref = f"{paper / 1e6:6.1f}M {100 * (c['total'] / paper - 1):+6.1f}%" if paper else ""
        print(
            f"{name:<15} {c['scene_encoder'] / 1e6:8.2f}M {c['alst'] / 1e6:8.2f}M {c['embeddings'] / 1e6:10.2f}M "
            f"{c['total'] / 1e6:8.2f}M {ref}"
        )


if __name__ == "__main__":
    print_parameter_counts()
