"""ALST, the Autoregressive Lane Sequence Transformer (TopoGPT section 3.4): the paper's model.

A decoder-only LLaMA-style transformer (as LlamaGen): RMSNorm, SwiGLU MLP, rotary attention through
`F.scaled_dot_product_attention` with optional grouped-query attention, a standard causal mask over the
sequence ``[scene prefix (N tokens) ; lane tokens (T)]``.

M-RoPE (Qwen2-VL, docs/design.md): every position carries three ids (t, h, w). Scene token (i, j) of the
(rows, cols) grid gets (0, i, j); lane token k (k = 0 is SOS) gets t = h = w = max(rows, cols) + k,
i.e. it continues right after the largest scene id, as Qwen2-VL does for text after an image. The
rotary pairs of each head are split 1/4 : 3/8 : 3/8 between the t, h and w ids
(`ModelConfig.mrope_section`); for lane tokens all three ids agree, so they reduce to 1-D RoPE.
Position ids and the cos/sin tables are computed from the layout on every call; `prefill` computes those
of every lane position at once for the decode steps that follow, and `clear_kv_cache` drops them with the cache.
Nothing positional is a parameter or a buffer.

KV cache: `set_kv_cache` preallocates (B, Hkv, N + block_size, hs) key/value buffers per layer,
registered with persistent=False so they never enter `state_dict` or checkpoints; `clear_kv_cache`
drops them. `prefill` fills the cache and computes logits for the last position only; `decode_step`
appends one token per sample (every sample of a batch sits at the same position, which the fixed-period
lane grammar makes natural).

Variants (`topogpt.models.point_heads`) subclass `ALST` and override three hooks: `condition` (what the
prefix gives the embeddings and the head besides attention: nothing here), `embed` and `head`. The caller of
`prefill` / `decode_step` keeps the condition's output with the prefix (`generate` does), so the model holds
no state besides the KV cache.
"""

from __future__ import annotations

import contextlib
import math

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.nn.attention import SDPBackend, sdpa_kernel

from topogpt.config import ModelConfig


# ---------------------------------------------------------------------------- M-RoPE
def build_position_ids(
    grid: tuple[int, int], num_lane_tokens: int, lane_start: int = 0, include_scene: bool = True, device=None
) -> torch.Tensor:
    """M-RoPE (t, h, w) ids of a [scene ; lane] layout.

    Args:
        grid: (rows, cols) of the scene-token grid (row-major flattening).
        num_lane_tokens: lane tokens in this chunk.
        lane_start: index k of the chunk's first lane token in the lane sequence (k = 0 is SOS).
        include_scene: prepend the rows * cols scene positions.
        device: torch device of the result.

    Returns:
        (3, L) int64 ids, L = rows * cols * include_scene + num_lane_tokens.
    """
    rows, cols = int(grid[0]), int(grid[1])
    k = torch.arange(lane_start, lane_start + num_lane_tokens, device=device) + max(rows, cols)
    lane = k[None].expand(3, -1)  # (3, T)
    if not include_scene:
        return lane
    i = torch.arange(rows, device=device).repeat_interleave(cols)  # (N,)
    j = torch.arange(cols, device=device).repeat(rows)  # (N,)
    scene = torch.stack([torch.zeros_like(i), i, j])  # (3, N)
    return torch.cat([scene, lane], dim=1)  # (3, N + T)


def build_mrope_cache(
    position_ids: torch.Tensor, head_size: int, section: tuple[int, int, int], base: float = 10000.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """cos / sin tables for M-RoPE.

    Rotary pair f (frequency base ** (-2 f / hs)) rotates by the id of the axis that owns it: pairs
    [0, s_t) follow t, [s_t, s_t + s_h) follow h, the rest follow w (Qwen2-VL `mrope_section`).

    Args:
        position_ids: (3, L) int ids from `build_position_ids`.
        head_size: hs.
        section: rotary pairs per axis, summing to hs // 2.
        base: RoPE base.

    Returns:
        cos, sin: (L, hs) float32, in the half-split ("rotate_half") layout.
    """
    pairs = head_size // 2
    inv_freq = base ** (-torch.arange(pairs, device=position_ids.device, dtype=torch.float32) * 2 / head_size)
    axis = torch.repeat_interleave(
        torch.arange(3, device=position_ids.device), torch.tensor(section).to(position_ids.device)
    )
    pos = position_ids.to(torch.float32)[axis]  # (3, L) -> (pairs, L)
    angles = pos.T * inv_freq  # (L, pairs)
    angles = torch.cat([angles, angles], dim=-1)  # (L, pairs) -> (L, hs)
    return angles.cos(), angles.sin()


def signed_sin(sin: torch.Tensor) -> torch.Tensor:
    """sin with its first half negated, the table `rotate` takes."""
    s1, s2 = sin.chunk(2, dim=-1)
    return torch.cat([-s1, s2], dim=-1)


def rotate(x: torch.Tensor, cos: torch.Tensor, sin_signed: torch.Tensor) -> torch.Tensor:
    """x * cos + rotate_half(x) * sin, with the sign of rotate_half in the table ((-x2) * sin is x2 * (-sin) exactly).

    x is (..., hs) with cos / sin_signed broadcasting to it, e.g. (B, L, H, hs) against (L, 1, hs).
    """
    x1, x2 = x.chunk(2, dim=-1)
    return x * cos + torch.cat([x2, x1], dim=-1) * sin_signed


def apply_rope(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotate (B, H, L, hs) by (L, hs) cos / sin (half-split layout)."""
    return rotate(x, cos, signed_sin(sin)).to(x.dtype)


# ---------------------------------------------------------------------------- blocks
class RMSNorm(nn.Module):
    """Root-mean-square norm (LLaMA), computed in float32."""

    def __init__(self, size: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.ones(size))
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        xf = x.float()
        xf = xf * torch.rsqrt(xf.pow(2).mean(-1, keepdim=True) + self.eps)
        return (xf * self.weight.float()).to(x.dtype)


class SwiGLU(nn.Module):
    """LLaMA MLP: proj(silu(fc_1 x) * fc_2 x)."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.fc_1 = nn.Linear(config.n_embd, config.intermediate_size, bias=config.bias)
        self.fc_2 = nn.Linear(config.n_embd, config.intermediate_size, bias=config.bias)
        self.proj = nn.Linear(config.intermediate_size, config.n_embd, bias=config.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(F.silu(self.fc_1(x)) * self.fc_2(x))


class KVCache(nn.Module):
    """Preallocated keys / values (B, Hkv, S, hs); non-persistent buffers, never in a state_dict."""

    def __init__(self, k_shape: tuple[int, int, int, int], device=None, dtype=None) -> None:
        super().__init__()
        self.register_buffer("k", torch.zeros(k_shape, device=device, dtype=dtype), persistent=False)
        self.register_buffer("v", torch.zeros(k_shape, device=device, dtype=dtype), persistent=False)

    def update(self, start: int, k: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Write (B, Hkv, L, hs) at [start, start + L) and return the filled prefix [0, start + L)."""
        b, _, n, _ = k.shape
        end = start + n
        if b > self.k.shape[0] or end > self.k.shape[2]:
            raise ValueError(
                f"KVCache: writing batch {b}, positions [{start}, {end}) into a cache of shape {tuple(self.k.shape)}"
            )
        self.k[:b, :, start:end] = k.to(self.k.dtype)
        self.v[:b, :, start:end] = v.to(self.v.dtype)
        return self.k[:b, :, :end], self.v[:b, :, :end]


_SDPA_BACKENDS = {
    "math": SDPBackend.MATH,
    "flash": SDPBackend.FLASH_ATTENTION,
    "efficient": SDPBackend.EFFICIENT_ATTENTION,
    "cudnn": SDPBackend.CUDNN_ATTENTION,
}


def attention_kernel(name: str) -> contextlib.AbstractContextManager:
    """The `sdpa_kernel` context of a `ModelConfig.attention_kernel` name ("auto": no restriction)."""
    return contextlib.nullcontext() if name == "auto" else sdpa_kernel(_SDPA_BACKENDS[name])


class CausalSelfAttention(nn.Module):
    """Multi-head / grouped-query attention with M-RoPE and an optional KV cache."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        hs, h, g = config.head_size, config.n_head, config.n_query_groups
        self.qkv = nn.Linear(config.n_embd, (h + 2 * g) * hs, bias=config.bias)
        self.proj = nn.Linear(h * hs, config.n_embd, bias=config.bias)
        self.kv_cache: KVCache | None = None

    def forward(self, x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor, start: int | None = None) -> torch.Tensor:
        """x (B, L, D); cos / sin (L, hs) rotary tables, sin as `signed_sin` gives it; start: the cache position."""
        # Notation: B batch, L chunk length, S cached length, D width,
        # H query heads, Hkv key/value heads (groups), hs head size.
        cfg = self.config
        b, n, _ = x.shape
        h, g, hs = cfg.n_head, cfg.n_query_groups, cfg.head_size
        qkv = self.qkv(x)  # (B, L, D) -> (B, L, (H + 2 Hkv) hs)
        qk = qkv[..., : (h + g) * hs].view(b, n, h + g, hs)  # queries and keys rotate together
        qk = rotate(qk, cos[:, None], sin[:, None])  # (B, L, H + Hkv, hs)
        q = qk[:, :, :h].transpose(1, 2)  # (B, L, H, hs) -> (B, H, L, hs)
        k = qk[:, :, h:].transpose(1, 2)  # (B, L, Hkv, hs) -> (B, Hkv, L, hs)
        v = qkv[..., (h + g) * hs :].view(b, n, g, hs).transpose(1, 2)  # (B, L, Hkv hs) -> (B, Hkv, L, hs)
        mask, causal = None, True
        if start is not None:  # cached path
            if self.kv_cache is None:
                raise RuntimeError("CausalSelfAttention: call ALST.set_kv_cache before prefill / decode_step")
            k, v = self.kv_cache.update(start, k, v)  # (B, Hkv, L, hs) -> (B, Hkv, S = start + L, hs)
            k, v = k.to(q.dtype), v.to(q.dtype)  # the cache keeps the weights' dtype; autocast may not
            if start > 0:
                causal = False
                if n > 1:  # chunk after a filled prefix: query i sees keys <= start + i
                    qi = torch.arange(start, start + n, device=x.device)[:, None]
                    mask = torch.arange(k.shape[2], device=x.device)[None] <= qi  # (L, S)
        with attention_kernel(cfg.attention_kernel):
            y = F.scaled_dot_product_attention(
                q,
                k,
                v,
                attn_mask=mask,
                is_causal=causal and mask is None,
                dropout_p=cfg.dropout if self.training else 0.0,
                enable_gqa=g != h,
            )  # (B, H, L, hs)
        y = y.transpose(1, 2).reshape(b, n, h * hs)  # (B, H, L, hs) -> (B, L, D)
        return self.proj(y)


class Block(nn.Module):
    """Pre-norm transformer block."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.norm_1 = RMSNorm(config.n_embd, config.norm_eps)
        self.attn = CausalSelfAttention(config)
        self.norm_2 = RMSNorm(config.n_embd, config.norm_eps)
        self.mlp = SwiGLU(config)
        self.drop = nn.Dropout(config.dropout)

    def forward(self, x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor, start: int | None = None) -> torch.Tensor:
        x = x + self.drop(self.attn(self.norm_1(x), cos, sin, start))
        return x + self.drop(self.mlp(self.norm_2(x)))


# ---------------------------------------------------------------------------- model
class ALST(nn.Module):
    """Scene-prefixed causal decoder over lane tokens."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        self.wte = nn.Embedding(config.padded_vocab_size, config.n_embd)
        self.blocks = nn.ModuleList(Block(config) for _ in range(config.n_layer))
        self.norm_f = RMSNorm(config.n_embd, config.norm_eps)
        self.lm_head = nn.Linear(config.n_embd, config.padded_vocab_size, bias=False)
        self._lane_rope: tuple | None = None  # (grid, cos, sin) of every lane position, from `prefill`
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """N(0, init_std) everywhere; residual projections scaled by 1 / sqrt(2 n_layer) (GPT-2)."""
        std = self.config.init_std
        for m in self.modules():
            if isinstance(m, (nn.Linear, nn.Embedding)):
                nn.init.normal_(m.weight, std=std)
                if getattr(m, "bias", None) is not None:
                    nn.init.zeros_(m.bias)
        for blk in self.blocks:
            for p in (blk.attn.proj.weight, blk.mlp.proj.weight):
                nn.init.normal_(p, std=std / math.sqrt(2 * self.config.n_layer))

    # ------------------------------------------------------------------ helpers
    def _rope(self, grid: tuple[int, int], n_lane: int, lane_start: int, with_scene: bool, device, dtype):
        """(L, hs) cos and `signed_sin` tables of a [scene ;] lane layout."""
        pos = build_position_ids(grid, n_lane, lane_start, with_scene, device)  # (3, L)
        cos, sin = build_mrope_cache(pos, self.config.head_size, self.config.mrope_section, self.config.rope_base)
        return cos.to(dtype), signed_sin(sin).to(dtype)

    def _check(self, prefix: torch.Tensor, tokens: torch.Tensor, grid: tuple[int, int]) -> None:
        rows, cols = grid
        if prefix.ndim != 3 or prefix.shape[1] != rows * cols or prefix.shape[2] != self.config.n_embd:
            raise ValueError(
                f"ALST: prefix must be (B, {rows}*{cols}, {self.config.n_embd}) for grid {tuple(grid)},"
                f" got {tuple(prefix.shape)}"
            )
        if tokens.ndim != 2 or tokens.shape[0] != prefix.shape[0]:
            raise ValueError(f"ALST: tokens must be (B={prefix.shape[0]}, T), got {tuple(tokens.shape)}")
        if tokens.shape[1] > self.config.block_size:
            raise ValueError(f"ALST: {tokens.shape[1]} lane tokens exceed block_size={self.config.block_size}")

    # ------------------------------------------------------------------ hooks of the variants
    def condition(self, prefix: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor | None:
        """What the (B, N, D) prefix gives `embed` and `head` besides attention: nothing in the paper's model."""
        return None

    def embed(self, tokens: torch.Tensor, context: torch.Tensor | None = None) -> torch.Tensor:
        """(B, T) ids -> (B, T, D) token embeddings."""
        return self.wte(tokens)

    def head(
        self, x: torch.Tensor, context: torch.Tensor | None = None, select: torch.Tensor | None = None
    ) -> torch.Tensor:
        """(B, L, D) or (B, D) states -> logits (B, L, V) / (B, V), or (S, V) for the `select`ed (B, L) positions."""
        x = self.norm_f(x)
        if select is not None:
            x = x[select]  # (B, L, D) -> (S, D): only the positions that are scored
        return self.lm_head(x)[..., : self.config.vocab_size]  # (..., Vp) -> (..., V)

    # ------------------------------------------------------------------ full recompute (training)
    def forward(
        self,
        prefix: torch.Tensor,
        tokens: torch.Tensor,
        grid: tuple[int, int],
        last_only: bool = False,
        select: torch.Tensor | None = None,
        context: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Teacher-forced logits, no cache.

        Args:
            prefix: (B, N, D) scene tokens (or any conditioning tokens on the same grid).
            tokens: (B, T) lane token ids (input side, usually ``ids[:, :-1]``).
            grid: (rows, cols) with rows * cols = N.
            last_only: LM head on the last position only (uncached decoding), (B, V).
            select: optional (B, T) bool; the LM head runs on those positions only (training skips the
                padding), (S, V) in row-major order.
            context: `condition(prefix, grid)`, when the caller has it already (computed here otherwise).

        Returns:
            (B, T, V) logits at the lane positions: row t predicts lane token t + 1.
        """
        # Notation: B batch, N scene tokens, T lane tokens, D width, V vocabulary (unpadded).
        self._check(prefix, tokens, grid)
        n = prefix.shape[1]
        prefix = prefix.to(self.wte.weight.dtype)
        if context is None:
            context = self.condition(prefix, grid)
        x = torch.cat([prefix, self.embed(tokens, context)], dim=1)  # (B, N + T, D)
        cos, sin = self._rope(grid, tokens.shape[1], 0, True, x.device, x.dtype)
        for blk in self.blocks:
            x = blk(x, cos, sin)
        if last_only:
            return self.head(x[:, -1], context)  # (B, N + T, D) -> (B, V)
        return self.head(x[:, n:], context, select)  # (B, N + T, D) -> (B, T, V) or (S, V)

    # ------------------------------------------------------------------ cached decoding
    def set_kv_cache(self, batch_size: int, max_seq_length: int | None = None, device=None, dtype=None) -> None:
        """Preallocate per-layer (B, Hkv, S, hs) caches, S = N + block_size by default (not checkpointed)."""
        s = self.config.max_seq_length if max_seq_length is None else int(max_seq_length)
        device = self.wte.weight.device if device is None else device
        dtype = self.wte.weight.dtype if dtype is None else dtype
        shape = (batch_size, self.config.n_query_groups, s, self.config.head_size)
        for blk in self.blocks:
            blk.attn.kv_cache = KVCache(shape, device=device, dtype=dtype)

    def clear_kv_cache(self) -> None:
        """Free the caches (and the rotary tables of the decode steps)."""
        for blk in self.blocks:
            blk.attn.kv_cache = None
        self._lane_rope = None

    def prefill(
        self, prefix: torch.Tensor, tokens: torch.Tensor, grid: tuple[int, int], context: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Fill the cache with [prefix ; tokens] and return (B, V) logits of the last position only.

        Args:
            prefix: (B, N, D) scene tokens.
            tokens: (B, T0) first lane tokens (usually just SOS, T0 = 1).
            grid: (rows, cols).
            context: `condition(prefix, grid)`; pass the same to every following `decode_step`.
        """
        self._check(prefix, tokens, grid)
        prefix = prefix.to(self.wte.weight.dtype)
        x = torch.cat([prefix, self.embed(tokens, context)], dim=1)  # (B, N + T0, D)
        cos, sin = self._rope(grid, tokens.shape[1], 0, True, x.device, x.dtype)
        for blk in self.blocks:
            x = blk(x, cos, sin, start=0)
        # every lane position's tables at once, for the decode steps (the same bits as one position at a time)
        self._lane_rope = (tuple(grid), *self._rope(grid, self.config.block_size, 0, False, x.device, x.dtype))
        return self.head(x[:, -1], context)  # (B, N + T0, D) -> (B, V)

    def decode_step(
        self, tokens: torch.Tensor, lane_pos: int, grid: tuple[int, int], context: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Append lane tokens at lane index `lane_pos` (all rows alike) and return (B, V) last logits.

        Args:
            tokens: (B,) or (B, L) lane token ids; the first sits at lane index `lane_pos`.
            lane_pos: index k of that token in the lane sequence (SOS is 0).
            grid: (rows, cols) of the prefix that was prefilled.
            context: the `condition` output given to `prefill`.
        """
        if tokens.ndim == 1:
            tokens = tokens[:, None]  # (B,) -> (B, 1)
        if lane_pos + tokens.shape[1] > self.config.block_size:
            raise ValueError(f"ALST: lane position {lane_pos + tokens.shape[1]} exceeds block_size")
        x = self.embed(tokens, context)  # (B, L) -> (B, L, D)
        tables = self._lane_rope
        if tables is not None and tables[0] == tuple(grid):
            cos, sin = (t[lane_pos : lane_pos + tokens.shape[1]] for t in tables[1:])
        else:  # no prefill of this grid before: compute them
            cos, sin = self._rope(grid, tokens.shape[1], lane_pos, False, x.device, x.dtype)
        start = grid[0] * grid[1] + lane_pos
        for blk in self.blocks:
            x = blk(x, cos, sin, start=start)
        return self.head(x[:, -1], context)  # (B, L, D) -> (B, V)
