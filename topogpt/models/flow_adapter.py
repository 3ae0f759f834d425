"""Perception adapter (TopoGPT fine-tuning): a noise-free flow from BEV tokens to the frozen scene tokens.

The source x0 is the (B, N, D) BEV token map (pooled to the scene-token grid, projected to D, LayerNorm'd);
the target x1 is the (B, N, D) output of the frozen pre-trained scene encoder on the clean raster, on the same
(rows, cols) grid with N = rows * cols, flattened row-major. There is no noise: the flow moves one modality onto
the other (CrossFlow, qihao067/CrossFlow `diffusion/flow_matching.py`; FlowTok, arXiv 2503.10772).

Velocity field: a small DiT over the N tokens (facebookresearch/DiT `models.py`): a fixed 2-D sin-cos position
embedding, adaLN-Zero blocks conditioned on the flow time t only (the source already carries the BEV content),
and an adaLN final layer. DiT's initialisation zeroes every modulation output and the final linear, so at init
the velocity is exactly 0 and the unrolled path is the identity: fine-tuning starts from "BEV tokens go straight
to the decoder" and learns the correction.

Training (TopoGPT / DESIGN.md): the flow-matching loss on the linear path z_t = (1 - t) x0 + t x1,
L_flow = MSE(v(z_t, t), x1 - x0) at t ~ logit-normal(0, 1) (`flow_loss`, CrossFlow without its sigma_min), and
the F-step Euler unroll from x0 (`unroll`), differentiable end to end, whose output X_bev feeds L_align =
MSE(X_bev, x1) and the ALST lane loss. The same F is used at inference, because the model is trained for that
discretisation. F = 0 is the paper's "without flow" ablation (Table 4, and Table 5's N_flow = 0): "the output
features of the DiT model are directly used as X_bev", i.e. the DiT runs once on x0 (at t = 0) and its output is
X_bev itself, a direct regression with no path and no L_flow (`direct`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Literal

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.utils.checkpoint import checkpoint as activation_checkpoint

TIME_FREQUENCY_DIM = 256
"""Width of the sinusoidal timestep features fed to the timestep MLP (DiT's `frequency_embedding_size`)."""

TIME_SCALE = 1000.0
"""t in [0, 1] is multiplied by this before the sinusoid (see `timestep_embedding`)."""

TimeSampling = Literal["logit_normal", "uniform"]


# ---------------------------------------------------------------------------- embeddings
def timestep_embedding(t: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """Sinusoidal features of flow times t in [0, 1] (DiT `TimestepEmbedder.timestep_embedding`).

    DiT designed the embedding for integer diffusion steps 0..999: its frequencies run from 1 down to
    1 / max_period, so the slow channels only turn over across a range of ~1000. CrossFlow feeds t in [0, 1]
    straight in, which leaves most channels nearly constant (cos ~ 1, sin ~ 0) for every t; scaling t by
    1000 first (`TIME_SCALE`) restores the range the embedding was designed for.

    Args:
        t: (B,) float flow times in [0, 1].
        dim: output width (odd widths get a zero last channel, as DiT).
        max_period: the slowest period, in scaled-time units.

    Returns:
        (B, dim) float32 features, [cos | sin].
    """
    if t.ndim != 1:
        raise ValueError(f"timestep_embedding: t must be (B,), got {tuple(t.shape)}")
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    args = (t.float() * TIME_SCALE)[:, None] * freqs[None]  # (B, 1) x (1, dim/2) -> (B, dim/2)
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)  # (B, dim/2) -> (B, 2 * (dim/2))
    if dim % 2:
        emb = torch.cat([emb, torch.zeros_like(emb[:, :1])], dim=-1)  # (B, dim - 1) -> (B, dim)
    return emb


def sincos_2d(grid: tuple[int, int], dim: int, base: float = 10000.0) -> torch.Tensor:
    """Fixed 2-D sin-cos position embedding of a row-major (rows, cols) token grid (DiT / MAE).

    The first dim / 2 channels encode the row index i, the last dim / 2 the column index j, each as
    [sin | cos] over dim / 4 frequencies base ** (-k / (dim / 4)).

    Args:
        grid: (rows, cols); token i * cols + j sits at row i, column j.
        dim: width D, a multiple of 4.
        base: the slowest period.

    Returns:
        (N, D) float32, N = rows * cols.
    """
    rows, cols = _check_grid(grid)
    if dim < 4 or dim % 4:
        raise ValueError(f"sincos_2d: dim must be a positive multiple of 4, got {dim}")
    omega = 1.0 / base ** (torch.arange(dim // 4, dtype=torch.float64) / (dim // 4))  # (D/4,)
    i = torch.arange(rows, dtype=torch.float64).repeat_interleave(cols)  # (N,)
    j = torch.arange(cols, dtype=torch.float64).repeat(rows)  # (N,)
    ai, aj = i[:, None] * omega[None], j[:, None] * omega[None]  # (N, 1) x (1, D/4) -> (N, D/4)
    emb = torch.cat([ai.sin(), ai.cos(), aj.sin(), aj.cos()], dim=-1)  # 4 x (N, D/4) -> (N, D)
    return emb.float()


def token_cosine(a: torch.Tensor, b: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """Mean per-token cosine similarity of two token maps (alignment logging: x_F against x1).

    Args:
        a: (B, N, D) tokens.
        b: (B, N, D) tokens.
        eps: the cosine's denominator floor.

    Returns:
        () scalar, the mean over B * N tokens of cos(a_bn, b_bn), float32.
    """
    if a.shape != b.shape or a.ndim != 3:
        raise ValueError(f"token_cosine: a and b must both be (B, N, D), got {tuple(a.shape)} and {tuple(b.shape)}")
    return F.cosine_similarity(a.float(), b.float(), dim=-1, eps=eps).mean()  # (B, N, D) -> (B, N) -> ()


def _check_grid(grid: tuple[int, int]) -> tuple[int, int]:
    if len(grid) != 2 or any(int(g) != g or g < 1 for g in grid):
        raise ValueError(f"grid must be (rows, cols) of positive ints, got {tuple(grid)}")
    return int(grid[0]), int(grid[1])


# ---------------------------------------------------------------------------- config
@dataclass
class FlowAdapterConfig:
    """Settings of `FlowAdapter` (the token grid comes from the scene encoder, not from here)."""

    width: int | None = None
    """Token width D; must equal the scene tokens' width (the ALST width), a multiple of 4 and of `heads`. None: not
    chosen yet (a fine-tuning run sets the pre-trained model's, `with_width`); `FlowAdapter` needs it set."""
    depth: int = 2
    """Number of adaLN-Zero DiT blocks."""
    heads: int = 4
    """Attention heads H per block."""
    mlp_ratio: float = 4.0
    """MLP hidden width / D."""
    steps: int = 6
    """Euler steps F of the unroll (N_flow), the same in training and inference; 0 = no flow: the DiT's output on the
    BEV tokens is X_bev itself (`FlowAdapter.direct`)."""
    time_sampling: TimeSampling = "logit_normal"
    """Distribution of t in `flow_loss`: "logit_normal" (sigmoid of N(0, 1), SD3 / CrossFlow) or "uniform"."""
    checkpoint: bool = False
    """Activation checkpointing per Euler step (memory grows linearly in F otherwise)."""

    def __post_init__(self) -> None:
        name = "FlowAdapterConfig"
        w = self.width
        if w is not None and (isinstance(w, bool) or not isinstance(w, int) or w < 4 or w % 4):
            raise ValueError(f"{name}: width must be a positive multiple of 4 (2-D sin-cos), got {w!r}")
        if isinstance(self.heads, bool) or not isinstance(self.heads, int) or self.heads < 1:
            raise ValueError(f"{name}: heads must be a positive int, got {self.heads!r}")
        if w is not None and w % self.heads:
            raise ValueError(f"{name}: width ({self.width}) must be divisible by heads ({self.heads})")
        if isinstance(self.depth, bool) or not isinstance(self.depth, int) or self.depth < 1:
            raise ValueError(f"{name}: depth must be a positive int, got {self.depth!r}")
        if not self.mlp_ratio > 0 or int((w or 4) * self.mlp_ratio) < 1:
            raise ValueError(f"{name}: mlp_ratio must be > 0 (and width * mlp_ratio >= 1), got {self.mlp_ratio!r}")
        if isinstance(self.steps, bool) or not isinstance(self.steps, int) or self.steps < 0:
            raise ValueError(f"{name}: steps must be an int >= 0 (0 = no flow: the DiT maps), got {self.steps!r}")
        if self.time_sampling not in ("logit_normal", "uniform"):
            raise ValueError(f"{name}: time_sampling must be 'logit_normal' or 'uniform', got {self.time_sampling!r}")
        if not isinstance(self.checkpoint, bool):
            raise ValueError(f"{name}: checkpoint must be a bool, got {self.checkpoint!r}")

    def with_width(self, width: int) -> FlowAdapterConfig:
        """This config at token width `width` (the pre-trained ALST's D); a different width already set is refused."""
        if self.width is not None and self.width != width:
            raise ValueError(f"FlowAdapterConfig: width {self.width}, but the pre-trained tokens are {width} wide")
        return replace(self, width=int(width))

    @property
    def head_size(self) -> int:
        """Per-head width hs = D / H."""
        return self.width // self.heads


# ---------------------------------------------------------------------------- blocks
def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """adaLN: x * (1 + scale) + shift, with (B, D) shift / scale broadcast over the (B, N, D) tokens."""
    return x * (1 + scale[:, None]) + shift[:, None]


class TimestepEmbedder(nn.Module):
    """t in [0, 1] -> (B, D): sinusoid (t x 1000) -> Linear -> SiLU -> Linear (DiT)."""

    def __init__(self, width: int, frequency_dim: int = TIME_FREQUENCY_DIM) -> None:
        super().__init__()
        self.frequency_dim = frequency_dim
        self.mlp = nn.Sequential(nn.Linear(frequency_dim, width), nn.SiLU(), nn.Linear(width, width))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        """(B,) flow times in [0, 1] -> (B, D) condition c."""
        f = timestep_embedding(t, self.frequency_dim)  # (B,) -> (B, 256)
        return self.mlp(f.to(self.mlp[0].weight.dtype))  # (B, 256) -> (B, D)


class SelfAttention(nn.Module):
    """Non-causal multi-head self-attention over the N tokens (timm `Attention`, qkv with bias, as DiT)."""

    def __init__(self, width: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, N, D) -> (B, N, D), every token attending to every token."""
        # B batch, N tokens, D width, H heads, hs head size
        b, n, d = x.shape
        qkv = self.qkv(x).view(b, n, 3, self.heads, d // self.heads)  # (B, N, D) -> (B, N, 3, H, hs)
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)  # (B, N, 3, H, hs) -> 3 x (B, H, N, hs)
        y = F.scaled_dot_product_attention(q, k, v)  # (B, H, N, hs)
        y = y.transpose(1, 2).reshape(b, n, d)  # (B, H, N, hs) -> (B, N, D)
        return self.proj(y)


class DiTBlock(nn.Module):
    """adaLN-Zero block: h += gate * f(LN(h) * (1 + scale) + shift) for f = attention, then the MLP.

    c -> SiLU -> Linear(D, 6D) gives (shift, scale, gate) for each branch; the LayerNorms have no affine
    parameters (eps 1e-6); the MLP is Linear(D, rD) -> GELU(tanh) -> Linear(rD, D). With the modulation output
    zeroed (`FlowAdapter.reset_parameters`) both gates are 0, so the block is the identity.
    """

    def __init__(self, width: int, heads: int, mlp_ratio: float = 4.0) -> None:
        super().__init__()
        hidden = int(width * mlp_ratio)
        self.norm1 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.attn = SelfAttention(width, heads)
        self.norm2 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.mlp = nn.Sequential(nn.Linear(width, hidden), nn.GELU(approximate="tanh"), nn.Linear(hidden, width))
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(width, 6 * width))

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        """(B, N, D) tokens, (B, D) condition -> (B, N, D)."""
        mod = self.adaLN_modulation(c).chunk(6, dim=-1)  # (B, D) -> 6 x (B, D)
        shift_msa, scale_msa, gate_msa, shift_mlp, scale_mlp, gate_mlp = mod
        x = x + gate_msa[:, None] * self.attn(modulate(self.norm1(x), shift_msa, scale_msa))
        return x + gate_mlp[:, None] * self.mlp(modulate(self.norm2(x), shift_mlp, scale_mlp))


class FinalLayer(nn.Module):
    """adaLN (shift, scale) on a non-affine LayerNorm, then Linear(D, D): the velocity head (DiT)."""

    def __init__(self, width: int) -> None:
        super().__init__()
        self.norm_final = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.linear = nn.Linear(width, width)
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(width, 2 * width))

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        """(B, N, D) tokens, (B, D) condition -> (B, N, D) velocity."""
        shift, scale = self.adaLN_modulation(c).chunk(2, dim=-1)  # (B, D) -> 2 x (B, D)
        return self.linear(modulate(self.norm_final(x), shift, scale))


# ---------------------------------------------------------------------------- model
class FlowAdapter(nn.Module):
    """Velocity field v(x, t) (a small DiT over the token grid) and its Euler unroll from BEV to scene tokens."""

    def __init__(self, config: FlowAdapterConfig, grid: tuple[int, int]) -> None:
        super().__init__()
        if config.width is None:
            raise ValueError("FlowAdapter: config.width is None: set the token width (FlowAdapterConfig.with_width)")
        self.config = config
        self.grid = _check_grid(grid)
        d = config.width
        # fixed, derived from the grid: a buffer kept out of the state_dict (nothing to load or mismatch)
        self.register_buffer("pos_embed", sincos_2d(self.grid, d), persistent=False)  # (N, D)
        self.t_embedder = TimestepEmbedder(d)
        self.blocks = nn.ModuleList(DiTBlock(d, config.heads, config.mlp_ratio) for _ in range(config.depth))
        self.final_layer = FinalLayer(d)
        self.reset_parameters()

    @property
    def num_tokens(self) -> int:
        """N = rows * cols."""
        return self.grid[0] * self.grid[1]

    def reset_parameters(self) -> None:
        """DiT `initialize_weights`: Xavier-uniform linears with zero bias, N(0, 0.02) timestep MLP, zero adaLN-Zero.

        Zeroing every modulation output makes every gate 0 (each block is the identity) and zeroing the final
        linear makes the velocity exactly 0, so `unroll` returns its input at init.
        """
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        nn.init.normal_(self.t_embedder.mlp[0].weight, std=0.02)
        nn.init.normal_(self.t_embedder.mlp[2].weight, std=0.02)
        for blk in self.blocks:
            nn.init.zeros_(blk.adaLN_modulation[-1].weight)
            nn.init.zeros_(blk.adaLN_modulation[-1].bias)
        for lin in (self.final_layer.adaLN_modulation[-1], self.final_layer.linear):
            nn.init.zeros_(lin.weight)
            nn.init.zeros_(lin.bias)

    # ------------------------------------------------------------------ checks
    def _check_tokens(self, name: str, x: torch.Tensor) -> None:
        n, d = self.num_tokens, self.config.width
        if x.ndim != 3 or x.shape[1] != n or x.shape[2] != d:
            rows, cols = self.grid
            raise ValueError(
                f"FlowAdapter: {name} must be (B, N={rows}*{cols}={n}, D={d}) for grid {self.grid},"
                f" got {tuple(x.shape)}"
            )

    def _check_steps(self, steps: int | None) -> int:
        steps = self.config.steps if steps is None else steps
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 0:
            raise ValueError(f"FlowAdapter: steps must be an int >= 0, got {steps!r}")
        return steps

    # ------------------------------------------------------------------ velocity field
    def velocity(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Predicted velocity v(x, t).

        Args:
            x: (B, N, D) tokens on the flow path.
            t: (B,) float flow times in [0, 1] (0 = BEV source, 1 = scene target); a 0-dim t is broadcast.

        Returns:
            (B, N, D) velocity, in x's dtype.
        """
        # B batch, N tokens = rows * cols, D width
        self._check_tokens("x", x)
        b = x.shape[0]
        if t.ndim == 0:
            t = t.expand(b)  # () -> (B,)
        if t.shape != (b,):
            raise ValueError(f"FlowAdapter: t must be (B={b},) or a scalar, got {tuple(t.shape)}")
        h = x + self.pos_embed.to(x.dtype)  # (B, N, D) + (N, D)
        c = self.t_embedder(t)  # (B,) -> (B, D)
        for blk in self.blocks:
            h = blk(h, c)
        return self.final_layer(h, c).to(x.dtype)  # (B, N, D)

    # ------------------------------------------------------------------ training
    def sample_time(
        self, batch_size: int, device: torch.device | str | None = None, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """Draw (B,) flow times in (0, 1) from `config.time_sampling` (on the generator's device, then moved)."""
        gen_device = generator.device if generator is not None else device
        if self.config.time_sampling == "logit_normal":
            t = torch.sigmoid(torch.randn(batch_size, generator=generator, device=gen_device))
        else:
            t = torch.rand(batch_size, generator=generator, device=gen_device)
        return t.to(device) if device is not None else t

    def flow_loss(self, x0: torch.Tensor, x1: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """L_flow: MSE between v(z_t, t) and the constant velocity x1 - x0 of the linear path.

        z_t = (1 - t) x0 + t x1 with one t per sample (`sample_time`); no sigma_min (the source is data, not
        noise, so the path need not avoid a degenerate start). Gradients reach the DiT and x0; x1, the frozen
        scene tokens, normally carries none.

        Args:
            x0: (B, N, D) BEV source tokens.
            x1: (B, N, D) scene target tokens.
            generator: optional torch.Generator for t (reproducible losses).

        Returns:
            () float32 loss.
        """
        self._check_tokens("x0", x0)
        if x1.shape != x0.shape:
            raise ValueError(f"FlowAdapter: x1 must have x0's shape {tuple(x0.shape)}, got {tuple(x1.shape)}")
        t = self.sample_time(x0.shape[0], x0.device, generator)  # (B,)
        tt = t.to(x0.dtype)[:, None, None]  # (B,) -> (B, 1, 1)
        z = (1 - tt) * x0 + tt * x1  # (B, N, D)
        v = self.velocity(z, t)  # (B, N, D)
        return F.mse_loss(v.float(), (x1 - x0).float())

    # ------------------------------------------------------------------ Euler unroll
    def _euler_step(self, x: torch.Tensor, t: torch.Tensor, dt: float) -> torch.Tensor:
        return x + dt * self.velocity(x, t)

    def unroll(self, x0: torch.Tensor, steps: int | None = None) -> torch.Tensor:
        """Deterministic Euler integration from t = 0 to 1: x_{k+1} = x_k + v(x_k, k / F) / F, k = 0..F-1.

        Differentiable: gradients flow through all F steps into the DiT and into x0 (and on to the BEV encoder).
        With `config.checkpoint` and grad enabled, each step's activations are recomputed in backward
        (torch.utils.checkpoint, non-reentrant), so memory no longer grows with F.

        Args:
            x0: (B, N, D) BEV source tokens.
            steps: F >= 1, default `config.steps` (for F = 0 use `forward`, which maps with `direct`).

        Returns:
            (B, N, D) adapted tokens x_F, the ALST prefix.
        """
        # B batch, N tokens, D width, F flow steps
        self._check_tokens("x0", x0)
        steps = self._check_steps(steps)
        if steps == 0:
            raise ValueError("FlowAdapter.unroll: steps must be >= 1 (0 steps is no flow: FlowAdapter.direct)")
        x, dt = x0, 1.0 / steps
        for k in range(steps):
            t = torch.full((x0.shape[0],), k / steps, device=x0.device, dtype=torch.float32)  # (B,)
            x = self._run(self._euler_step, x, t, dt)
        return x

    def direct(self, x0: torch.Tensor) -> torch.Tensor:
        """The paper's "without flow" adapter: the DiT's output on x0 (at t = 0) is X_bev itself (module docstring).

        No path and no Euler step: the velocity field's network is used as a plain token-to-token regression, trained
        by L_align and L_lane only. At init its output is 0 (DiT's zeroed final layer), and every parameter of the DiT
        receives a gradient from the first step on.
        """
        self._check_tokens("x0", x0)
        t = torch.zeros(x0.shape[0], device=x0.device, dtype=torch.float32)  # (B,)
        return self._run(self.velocity, x0, t)

    def _run(self, fn, *args):
        """fn(*args), with its activations recomputed in backward where `config.checkpoint` asks and grad is on."""
        if self.config.checkpoint and torch.is_grad_enabled():
            return activation_checkpoint(fn, *args, use_reentrant=False)
        return fn(*args)

    def forward(self, x0: torch.Tensor, steps: int | None = None) -> torch.Tensor:
        """(B, N, D) BEV tokens -> (B, N, D) adapted tokens X_bev: `unroll` over F >= 1 steps, `direct` for F = 0."""
        steps = self._check_steps(steps)
        return self.direct(x0) if steps == 0 else self.unroll(x0, steps)


__all__ = [
    "DiTBlock",
    "FinalLayer",
    "FlowAdapter",
    "FlowAdapterConfig",
    "SelfAttention",
    "TimestepEmbedder",
    "modulate",
    "sincos_2d",
    "timestep_embedding",
    "token_cosine",
]
