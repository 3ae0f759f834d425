"""Model-architecture configs and the preset registry (litgpt `config.py` style, without the family sprawl).

`ModelConfig` holds everything the scene encoder and the paper's ALST need; `__post_init__` derives and
validates the rest (head size, padded vocabulary, GQA groups, M-RoPE sections, scene grid). Defaults are the
tiny CPU model; presets live in `name_to_config` and are read by `ModelConfig.from_name(name, **overrides)`.
A run names its preset and overrides fields (`PretrainModule(preset=..., config=ModelOverrides(...))`, YAML
`model.init_args.preset` / `model.init_args.config.<field>`): YAML never re-lists a preset.

`vocab_size`, `block_size` and `raster_size` belong to the data: the `PretrainModule` sets them from its
tokenizer and BEV grid (`topogpt.data.scene.bev`); their defaults are the paper's.

Parameter counts of the presets (`topogpt.models.count_parameters`, `python -m topogpt.models`): scene
encoder + ALST, token embedding and LM head included (untied), KV cache excluded (it is not a parameter). The
paper gives only the totals (24.7 M / 45.9 M / 91.3 M); widths and depths below are our choice (LlamaGen-like
shapes, SwiGLU width ~8/3 D rounded to a multiple of 64) tuned to land within 2 % of those totals with the
default tokenizer (64 x 64 bins, 4100 ids -> 4160 padded).
"""

from __future__ import annotations

import math
import typing
from dataclasses import dataclass, field, fields, make_dataclass
from typing import Any, Literal

from topogpt.data.scene.bev import NUM_SPECIAL, PAPER_BEV, max_length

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

    # ---------------------------------------------------------------- vocabulary / sequence (the data's)
    vocab_size: int = PAPER_BEV.vocab_size
    """Token ids (special + point tokens); set from the tokenizer."""
    padding_multiple: int = 64
    """The embedding / LM head rows are padded to a multiple of this."""
    padded_vocab_size: int = field(init=False)
    """Derived: vocab_size rounded up to padding_multiple."""
    block_size: int = max_length(120)
    """Longest lane-token sequence (tokenizer.max_length, set from it); sizes the KV cache with the scene prefix."""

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
    raster_size: tuple[int, int] = PAPER_BEV.raster_size
    """(Y, X) pixels of the scene raster (set from the BEV grid)."""
    encoder_channels: tuple[int, ...] = (16, 32, 64, 64)
    """Channels of each stride-2 CNN stage; the stride is 2 ** len(encoder_channels)."""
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
    def from_name(cls, name: str, /, **overrides: Any) -> ModelConfig:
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


#: `ModelConfig` fields that come from the data (tokenizer, BEV grid), never from a run's model settings.
DATA_FIELDS = ("vocab_size", "block_size", "raster_size")


def _overrides_of(cls: type, exclude: tuple[str, ...]) -> type:
    """A dataclass with the constructor fields of `cls` (but `exclude`), typed optional, None = "not set"."""
    hints = typing.get_type_hints(cls)
    spec = [
        (f.name, hints[f.name] | None, field(default=None)) for f in fields(cls) if f.init and f.name not in exclude
    ]
    name = f"{cls.__name__.removesuffix('Config')}Overrides"
    doc = f"Fields of `{cls.__name__}` to override in a preset (None: the preset's value; see `{cls.__name__}`)."
    return make_dataclass(name, spec, namespace={"__doc__": doc, "__module__": __name__})


ModelOverrides = _overrides_of(ModelConfig, DATA_FIELDS)
"""`ModelConfig` fields that a run sets on top of its preset (`PretrainModule(config=...)`); None = not set."""


def overrides_dict(overrides: Any) -> dict[str, Any]:
    """The fields a `ModelOverrides`, a `ModelConfig` (all of its fields) or a dict sets, as a plain dict."""
    if overrides is None:
        return {}
    if isinstance(overrides, ModelConfig):
        return overrides.to_dict()
    if isinstance(overrides, dict):
        d = dict(overrides)
    else:
        d = {f.name: getattr(overrides, f.name) for f in fields(overrides)}
    known = {f.name for f in fields(ModelConfig) if f.init}
    if unknown := sorted(set(d) - known):
        raise ValueError(f"model config: unknown field(s) {unknown}; ModelConfig fields are {sorted(known)}")
    return {k: v for k, v in d.items() if v is not None}
