"""ALST, the Autoregressive Lane Sequence Transformer (TopoGPT section 3.4).

A decoder-only LLaMA-style transformer (as LlamaGen): RMSNorm, SwiGLU MLP, rotary attention through
`F.scaled_dot_product_attention` with optional grouped-query attention, a standard causal mask over the
sequence ``[scene prefix (N tokens) ; lane tokens (T)]``.

M-RoPE (Qwen2-VL, DESIGN.md): every position carries three ids (t, h, w). Scene token (i, j) of the
(rows, cols) grid gets (0, i, j); lane token k (k = 0 is SOS) gets t = h = w = max(rows, cols) + k,
i.e. it continues right after the largest scene id, as Qwen2-VL does for text after an image. The
rotary pairs of each head are split 1/4 : 3/8 : 3/8 between the t, h and w ids
(`ModelConfig.mrope_section`); for lane tokens all three ids agree, so they reduce to 1-D RoPE.
Position ids and the cos/sin tables are computed from the layout on every call; nothing positional
is stored.

KV cache: `set_kv_cache` preallocates (B, Hkv, N + block_size, hs) key/value buffers per layer,
registered with persistent=False so they never enter `state_dict` or checkpoints; `clear_kv_cache`
drops them. `prefill` fills the cache and computes logits for the last position only; `decode_step`
appends one token per sample (every sample of a batch sits at the same position, which the fixed-period
lane grammar makes natural).

Scene-aligned point logits (`ModelConfig.point_scene_head`, off by default, on in the CARLA main job):
`ScenePointHead` expands each prefix token into features of the point cells its patch covers and adds
``query(h_t) . feature(cell)`` to every point token's logit, so pointing at a place the condition shows
is one dot product. It is computed from the prefix alone (never from the raster), so a fine-tuned model
whose prefix comes from the perception adapter uses it unchanged (on the same token grid, `scene_grid`).
`prefill` keeps the cell features for the following `decode_step` calls next to the KV cache;
`set_kv_cache` and `clear_kv_cache` drop them.
"""

from __future__ import annotations

import contextlib
import math

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.nn.attention import SDPBackend, sdpa_kernel

from topogpt.config import ModelConfig
from topogpt.types import NUM_SPECIAL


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


def apply_rope(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotate (B, H, L, hs) by (L, hs) cos / sin (half-split layout)."""
    x1, x2 = x.chunk(2, dim=-1)
    rotated = torch.cat([-x2, x1], dim=-1)
    return (x * cos + rotated * sin).to(x.dtype)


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
        # Notation: B batch, L chunk length, S cached length, D width,
        # H query heads, Hkv key/value heads (groups), hs head size.
        cfg = self.config
        b, n, _ = x.shape
        h, g, hs = cfg.n_head, cfg.n_query_groups, cfg.head_size
        q, k, v = self.qkv(x).split([h * hs, g * hs, g * hs], dim=-1)  # (B, L, D) -> (B, L, (H + 2 Hkv) hs)
        q = q.view(b, n, h, hs).transpose(1, 2)  # (B, L, H hs) -> (B, H, L, hs)
        k = k.view(b, n, g, hs).transpose(1, 2)  # (B, L, Hkv hs) -> (B, Hkv, L, hs)
        v = v.view(b, n, g, hs).transpose(1, 2)  # (B, L, Hkv hs) -> (B, Hkv, L, hs)
        q, k = apply_rope(q, cos, sin), apply_rope(k, cos, sin)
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


def point_cells(tokens: torch.Tensor, point_grid: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """(...) token ids -> (...) grid cell index qy * nx + qx (clamped into the grid) and (...) is-a-point mask."""
    nx, ny = point_grid
    cell = tokens - NUM_SPECIAL
    point = (cell >= 0) & (cell < nx * ny)
    return cell.clamp(0, nx * ny - 1), point


class ScenePointHead(nn.Module):
    """Point-cell features from the scene prefix, and the logits / embeddings they give point tokens.

    Scene token (i, j) covers a patch of the BEV range; one Linear expands it into a (sy, sx) block of
    `point_scene_dim` features (sy, sx = point bins per token, rounded up), the blocks tile a fine map
    over the whole range, and bilinear sampling at the centre of every point bin (the tokenizer's
    de-quantisation rule) gives (B, ny * nx, dp) cell features in token order (qy * nx + qx).
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        rows, cols = config.scene_grid
        nx, ny = config.point_grid
        self.sub = (math.ceil(ny / rows), math.ceil(nx / cols))
        dp = config.point_scene_dim
        self.expand = nn.Linear(config.n_embd, self.sub[0] * self.sub[1] * dp)
        self.query = nn.Linear(config.n_embd, dp, bias=False)
        self.embed = nn.Linear(dp, config.n_embd, bias=False) if config.point_scene_embedding else None

    def _centres(self, device, dtype) -> torch.Tensor:
        """(1, ny, nx, 2) grid_sample coordinates (x, y in [-1, 1]) of the point-bin centres."""
        nx, ny = self.config.point_grid

        def axis(n: int) -> torch.Tensor:  # bin q's centre as a fraction of the range: (q + 0.5) / (n - 1), <= 1
            return (((torch.arange(n, device=device, dtype=dtype) + 0.5) / (n - 1)).clamp(max=1.0)) * 2 - 1

        gy, gx = torch.meshgrid(axis(ny), axis(nx), indexing="ij")
        return torch.stack([gx, gy], dim=-1)[None]

    def cells(self, prefix: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
        """(B, N, D) prefix on `grid` -> (B, ny * nx, dp) point-cell features."""
        # B batch, N = rows * cols tokens, sy / sx sub-cells per token, dp feature width
        rows, cols = grid
        if (rows, cols) != tuple(self.config.scene_grid):
            raise ValueError(f"ScenePointHead: prefix grid {tuple(grid)} != scene_grid {self.config.scene_grid}")
        b, dp = prefix.shape[0], self.config.point_scene_dim
        sy, sx = self.sub
        f = self.expand(prefix).view(b, rows, cols, sy, sx, dp)  # (B, N, D) -> (B, rows, cols, sy, sx, dp)
        f = f.permute(0, 5, 1, 3, 2, 4).reshape(b, dp, rows * sy, cols * sx)  # fine map (B, dp, rows sy, cols sx)
        centres = self._centres(f.device, torch.float32).expand(b, -1, -1, -1)  # fp32: bf16 would shift them
        cells = F.grid_sample(f.float(), centres, mode="bilinear", padding_mode="border", align_corners=False)
        return cells.to(f.dtype).flatten(2).transpose(1, 2)  # (B, dp, ny, nx) -> (B, ny * nx, dp)

    def logits(self, x: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
        """(B, L, D) normed states, (B, C, dp) cells -> (B, L, C) point logits."""
        return torch.matmul(self.query(x), cells.transpose(1, 2)) * self.config.point_scene_dim**-0.5

    def embedding(self, cell: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
        """(B, T) cell indices, (B, C, dp) cells -> (B, T, D) embeddings of those cells' features."""
        picked = torch.gather(cells, 1, cell[..., None].expand(-1, -1, cells.shape[-1]))  # (B, T, dp)
        return self.embed(picked)


# ---------------------------------------------------------------------------- model
class ALST(nn.Module):
    """Scene-prefixed causal decoder over lane tokens."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        self.wte = nn.Embedding(config.padded_vocab_size, config.n_embd)
        if config.point_axis_embedding:
            nx, ny = config.point_grid
            self.wte_x = nn.Embedding(nx, config.n_embd)  # column of a point token
            self.wte_y = nn.Embedding(ny, config.n_embd)  # row of a point token
        if config.point_axis_head:
            self.head_xy = nn.Linear(config.n_embd, sum(config.point_grid), bias=False)  # column, row logits
        self.scene_point = ScenePointHead(config) if config.point_scene_head else None
        self._cells: torch.Tensor | None = None  # prefill's point-cell features for decode_step (not state)
        self.blocks = nn.ModuleList(Block(config) for _ in range(config.n_layer))
        self.norm_f = RMSNorm(config.n_embd, config.norm_eps)
        self.lm_head = nn.Linear(config.n_embd, config.padded_vocab_size, bias=False)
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
        pos = build_position_ids(grid, n_lane, lane_start, with_scene, device)  # (3, L)
        cos, sin = build_mrope_cache(pos, self.config.head_size, self.config.mrope_section, self.config.rope_base)
        return cos.to(dtype), sin.to(dtype)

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

    def _embed(self, tokens: torch.Tensor, cells: torch.Tensor | None = None) -> torch.Tensor:
        """(B, T) ids -> (B, T, D): the token table, plus column + row embeddings and the scene-cell
        feature (when configured) for point tokens."""
        x = self.wte(tokens)
        cfg = self.config
        if not (cfg.point_axis_embedding or cfg.point_scene_embedding):
            return x
        cell, point = point_cells(tokens, cfg.point_grid)
        extra = 0
        if cfg.point_axis_embedding:
            nx = cfg.point_grid[0]
            extra = self.wte_x(cell % nx) + self.wte_y(cell // nx)  # (B, T, D)
        if cfg.point_scene_embedding:
            extra = extra + self.scene_point.embedding(cell, cells).to(x.dtype)  # (B, T, D)
        return x + extra * point[..., None].to(x.dtype)

    def _head(
        self, x: torch.Tensor, cells: torch.Tensor | None = None, select: torch.Tensor | None = None
    ) -> torch.Tensor:
        """(B, L, D) or (B, D) states -> logits (B, L, V) / (B, V), or (S, V) for the `select`ed (B, L) positions.

        The point-token terms (per-axis logits, scene pointer logits) are summed into one (..., C) block and
        padded onto the LM head's output out of place (an in-place add into a slice would cost a copy of the
        whole (B, L, V) gradient in backward). `select` spares the LM head and the per-axis terms at the other
        positions; the scene pointer logits are one (B, L, C) batched matmul, computed for all and then selected.
        """
        cfg = self.config
        x = self.norm_f(x)
        scene = None
        if cfg.point_scene_head:
            scene = self.scene_point.logits(x[:, None] if x.ndim == 2 else x, cells)  # (B, L, C)
            scene = scene[:, 0] if x.ndim == 2 else scene
        if select is not None:
            x = x[select]  # (B, L, D) -> (S, D): only the positions that are scored
            scene = None if scene is None else scene[select]
        logits = self.lm_head(x)  # (..., Vp)
        extra = scene
        if cfg.point_axis_head:
            nx, ny = cfg.point_grid
            lx, ly = self.head_xy(x).split([nx, ny], dim=-1)  # (..., nx), (..., ny)
            axes = (ly[..., :, None] + lx[..., None, :]).flatten(-2)  # (..., ny * nx); token = qy * nx + qx
            extra = axes if extra is None else extra + axes
        if extra is not None:
            c = extra.shape[-1]
            logits = logits + F.pad(extra, (NUM_SPECIAL, cfg.padded_vocab_size - NUM_SPECIAL - c))
        return logits[..., : cfg.vocab_size]

    def _scene_cells(self, prefix: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor | None:
        return self.scene_point.cells(prefix, grid) if self.scene_point is not None else None

    # ------------------------------------------------------------------ full recompute (training)
    def forward(
        self,
        prefix: torch.Tensor,
        tokens: torch.Tensor,
        grid: tuple[int, int],
        last_only: bool = False,
        select: torch.Tensor | None = None,
        return_cells: bool = False,
    ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor | None]:
        """Teacher-forced logits, no cache.

        Args:
            prefix: (B, N, D) scene tokens (or any conditioning tokens on the same grid).
            tokens: (B, T) lane token ids (input side, usually ``ids[:, :-1]``).
            grid: (rows, cols) with rows * cols = N.
            last_only: LM head on the last position only (uncached decoding), (B, V).
            select: optional (B, T) bool; the LM head runs on those positions only (training skips the
                padding), (S, V) in row-major order.
            return_cells: also return the scene point head's (B, ny * nx, dp) cell features (None without
                the head), for losses on them (`PretrainModule` endpoint_loss_weight).

        Returns:
            (B, T, V) logits at the lane positions: row t predicts lane token t + 1; with `return_cells`,
            (logits, cells).
        """
        # Notation: B batch, N scene tokens, T lane tokens, D width, V vocabulary (unpadded).
        self._check(prefix, tokens, grid)
        n = prefix.shape[1]
        prefix = prefix.to(self.wte.weight.dtype)
        cells = self._scene_cells(prefix, grid)  # (B, ny * nx, dp) or None
        x = torch.cat([prefix, self._embed(tokens, cells)], dim=1)  # (B, N + T, D)
        cos, sin = self._rope(grid, tokens.shape[1], 0, True, x.device, x.dtype)
        for blk in self.blocks:
            x = blk(x, cos, sin)
        if last_only:
            logits = self._head(x[:, -1], cells)  # (B, N + T, D) -> (B, V)
        else:
            logits = self._head(x[:, n:], cells, select)  # (B, N + T, D) -> (B, T, V) or (S, V)
        return (logits, cells) if return_cells else logits

    # ------------------------------------------------------------------ cached decoding
    def set_kv_cache(self, batch_size: int, max_seq_length: int | None = None, device=None, dtype=None) -> None:
        """Preallocate per-layer (B, Hkv, S, hs) caches, S = N + block_size by default (not checkpointed)."""
        s = self.config.max_seq_length if max_seq_length is None else int(max_seq_length)
        device = self.wte.weight.device if device is None else device
        dtype = self.wte.weight.dtype if dtype is None else dtype
        shape = (batch_size, self.config.n_query_groups, s, self.config.head_size)
        for blk in self.blocks:
            blk.attn.kv_cache = KVCache(shape, device=device, dtype=dtype)
        self._cells = None  # a new cache needs its own prefill

    def clear_kv_cache(self) -> None:
        """Free the caches."""
        for blk in self.blocks:
            blk.attn.kv_cache = None
        self._cells = None

    def prefill(self, prefix: torch.Tensor, tokens: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
        """Fill the cache with [prefix ; tokens] and return (B, V) logits of the last position only.

        Args:
            prefix: (B, N, D) scene tokens.
            tokens: (B, T0) first lane tokens (usually just SOS, T0 = 1).
            grid: (rows, cols).
        """
        self._check(prefix, tokens, grid)
        prefix = prefix.to(self.wte.weight.dtype)
        self._cells = self._scene_cells(prefix, grid)  # kept for decode_step, like the KV cache
        x = torch.cat([prefix, self._embed(tokens, self._cells)], dim=1)  # (B, N + T0, D)
        cos, sin = self._rope(grid, tokens.shape[1], 0, True, x.device, x.dtype)
        for blk in self.blocks:
            x = blk(x, cos, sin, start=0)
        return self._head(x[:, -1], self._cells)  # (B, N + T0, D) -> (B, V)

    def decode_step(self, tokens: torch.Tensor, lane_pos: int, grid: tuple[int, int]) -> torch.Tensor:
        """Append lane tokens at lane index `lane_pos` (all rows alike) and return (B, V) last logits.

        Args:
            tokens: (B,) or (B, L) lane token ids; the first sits at lane index `lane_pos`.
            lane_pos: index k of that token in the lane sequence (SOS is 0).
            grid: (rows, cols) of the prefix that was prefilled.
        """
        if tokens.ndim == 1:
            tokens = tokens[:, None]  # (B,) -> (B, 1)
        if lane_pos + tokens.shape[1] > self.config.block_size:
            raise ValueError(f"ALST: lane position {lane_pos + tokens.shape[1]} exceeds block_size")
        cells = self._cells
        if self.scene_point is not None:
            if cells is None:
                raise RuntimeError("ALST.decode_step: call prefill first (the scene point head needs its cells)")
            if tokens.shape[0] > cells.shape[0]:
                raise ValueError(f"ALST.decode_step: batch {tokens.shape[0]} > the prefilled batch {cells.shape[0]}")
            cells = cells[: tokens.shape[0]]
        x = self._embed(tokens, cells)  # (B, L) -> (B, L, D)
        cos, sin = self._rope(grid, tokens.shape[1], lane_pos, False, x.device, x.dtype)
        start = grid[0] * grid[1] + lane_pos
        for blk in self.blocks:
            x = blk(x, cos, sin, start=start)
        return self._head(x[:, -1], cells)  # (B, L, D) -> (B, V)
