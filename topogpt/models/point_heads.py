"""ALST with point heads: the variant that lets the tiny CPU prior learn to read its raster in minutes.

The paper's ALST (`topogpt.models.alst`) learns where a lane lies from one embedding row and one LM-head
row per point cell, and must decode where the condition draws a lane from rotary phases in attention.
This variant (litgpt's `adapter.py` pattern: a subclass with its own config, no flags in the paper's model)
adds four terms, each of which raised the CPU main job's learning (docs/results.md):

- per-axis embeddings: every point token's embedding gains a learned column and row embedding, so tokens of
  neighbouring cells share what they learn about their place;
- per-axis logits: every point token's logit gains a column and a row logit (log-linear in the cell's column
  and row), 64 + 64 shared rows instead of one row per cell;
- pointer logits (`PointerHead`): every prefix token is expanded (one Linear) into features of the point
  cells its patch covers, sampled at each bin centre; a point token's logit gains the dot product of the
  decoder state with its cell's feature, so pointing at a place the condition shows is one dot product;
- pointer embeddings: each point token's embedding also gains its cell's feature (projected to D), so the
  decoder sees what the condition shows where its last point lies.

The pointer terms are computed from the prefix alone (`condition`), never from the raster, so a fine-tuned
model whose prefix comes from the perception adapter uses them unchanged (on the same token grid).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from topogpt.config import ModelConfig
from topogpt.data.scene.bev import NUM_SPECIAL, BEVGrid
from topogpt.models.alst import ALST, Block, RMSNorm


@dataclass
class PointHeadsConfig:
    """Settings of `ALSTWithPointHeads` (the point grid is the BEV grid's)."""

    pointer_dim: int = 32
    """Width dp of the pointer head's cell features."""

    def __post_init__(self) -> None:
        if self.pointer_dim < 1:
            raise ValueError(f"PointHeadsConfig: pointer_dim must be >= 1, got {self.pointer_dim}")


class PointerHead(nn.Module):
    """Point-cell features from the prefix, and the logits / embeddings they give point tokens.

    Prefix token (i, j) covers a patch of the BEV box; one Linear expands it into a (sy, sx) block of
    `pointer_dim` features (sy, sx = point bins per token, rounded up), the blocks tile a fine map over the
    whole box, and bilinear sampling at the centre of every point bin (`BEVGrid.centres_for_grid_sample`, the
    tokenizer's de-quantisation rule) gives (B, ny * nx, dp) cell features in token order (qy * nx + qx).
    """

    def __init__(self, config: ModelConfig, heads: PointHeadsConfig, bev: BEVGrid) -> None:
        super().__init__()
        self.scene_grid, self.bev, self.dim = tuple(config.scene_grid), bev, heads.pointer_dim
        rows, cols = config.scene_grid
        self.sub = (math.ceil(bev.n_bins_y / rows), math.ceil(bev.n_bins_x / cols))
        self.expand = nn.Linear(config.n_embd, self.sub[0] * self.sub[1] * self.dim)
        self.query = nn.Linear(config.n_embd, self.dim, bias=False)
        self.embed = nn.Linear(self.dim, config.n_embd, bias=False)

    def cells(self, prefix: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
        """(B, N, D) prefix on `grid` -> (B, ny * nx, dp) point-cell features."""
        # B batch, N = rows * cols tokens, sy / sx sub-cells per token, dp feature width
        rows, cols = grid
        if (rows, cols) != self.scene_grid:
            raise ValueError(f"PointerHead: prefix grid {tuple(grid)} != scene_grid {self.scene_grid}")
        b, dp = prefix.shape[0], self.dim
        sy, sx = self.sub
        f = self.expand(prefix).view(b, rows, cols, sy, sx, dp)  # (B, N, D) -> (B, rows, cols, sy, sx, dp)
        f = f.permute(0, 5, 1, 3, 2, 4).reshape(b, dp, rows * sy, cols * sx)  # fine map (B, dp, rows sy, cols sx)
        centres = self.bev.centres_for_grid_sample(f.device, torch.float32).expand(b, -1, -1, -1)  # fp32, not bf16
        cells = F.grid_sample(f.float(), centres, mode="bilinear", padding_mode="border", align_corners=False)
        return cells.to(f.dtype).flatten(2).transpose(1, 2)  # (B, dp, ny, nx) -> (B, ny * nx, dp)

    def logits(self, x: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
        """(B, L, D) normed states, (B, C, dp) cells -> (B, L, C) point logits."""
        return torch.matmul(self.query(x), cells.transpose(1, 2)) * self.dim**-0.5

    def embedding(self, cell: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
        """(B, T) cell indices, (B, C, dp) cells -> (B, T, D) embeddings of those cells' features."""
        picked = torch.gather(cells, 1, cell[..., None].expand(-1, -1, cells.shape[-1]))  # (B, T, dp)
        return self.embed(picked)


class EndpointHead(nn.Linear):
    """Start / end logits of every pointer cell: (B, C, dp) -> (B, C, 2), the layer the auxiliary endpoint loss
    trains (`topogpt.losses.EndpointLoss`)."""

    def __init__(self, pointer_dim: int) -> None:
        super().__init__(pointer_dim, 2)


class ALSTWithPointHeads(ALST):
    """The paper's ALST plus per-axis and pointer terms on the point tokens (see the module docstring).

    Args:
        config: the ALST architecture.
        heads: the point heads' settings.
        bev: the BEV grid of the point tokens (bins per axis, bin centres).
    """

    def __init__(self, config: ModelConfig, heads: PointHeadsConfig, bev: BEVGrid) -> None:
        # Built here rather than by ALST.__init__ (litgpt's adapter / lora pattern), so the point terms sit between
        # the token table and the blocks, as they always have: a seed gives the same initial weights as before.
        nn.Module.__init__(self)
        if bev.vocab_size != config.vocab_size:
            raise ValueError(
                f"ALSTWithPointHeads: the BEV grid's {bev.n_bins_x} x {bev.n_bins_y} bins give vocab_size "
                f"{bev.vocab_size}, the config has vocab_size={config.vocab_size}"
            )
        self.config, self.bev = config, bev
        self.wte = nn.Embedding(config.padded_vocab_size, config.n_embd)
        self.wte_x = nn.Embedding(bev.n_bins_x, config.n_embd)  # column of a point token
        self.wte_y = nn.Embedding(bev.n_bins_y, config.n_embd)  # row of a point token
        self.head_xy = nn.Linear(config.n_embd, bev.n_bins_x + bev.n_bins_y, bias=False)  # column, row logits
        self.pointer = PointerHead(config, heads, bev)
        self.blocks = nn.ModuleList(Block(config) for _ in range(config.n_layer))
        self.norm_f = RMSNorm(config.n_embd, config.norm_eps)
        self.lm_head = nn.Linear(config.n_embd, config.padded_vocab_size, bias=False)
        self.reset_parameters()  # N(0, init_std) for every Linear / Embedding, the point terms' included

    def condition(self, prefix: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
        """(B, N, D) prefix -> (B, ny * nx, dp) pointer cell features."""
        return self.pointer.cells(prefix.to(self.wte.weight.dtype), grid)

    def _cells_of(self, context: torch.Tensor | None, batch: int) -> torch.Tensor:
        if context is None:
            raise RuntimeError("ALSTWithPointHeads: pass context=alst.condition(prefix, grid) (its pointer cells)")
        if context.shape[0] != batch:
            raise ValueError(f"ALSTWithPointHeads: context of batch {context.shape[0]} for {batch} sequences")
        return context

    def embed(self, tokens: torch.Tensor, context: torch.Tensor | None = None) -> torch.Tensor:
        """(B, T) ids -> (B, T, D): the token table, plus column + row embeddings and the pointer cell feature of
        point tokens."""
        cells = self._cells_of(context, tokens.shape[0])
        x = self.wte(tokens)
        cell, point = self.bev.token_cells(tokens)
        qx, qy = self.bev.cell_bins(cell)
        extra = self.wte_x(qx) + self.wte_y(qy)  # (B, T, D)
        extra = extra + self.pointer.embedding(cell, cells).to(x.dtype)  # (B, T, D)
        return x + extra * point[..., None].to(x.dtype)

    def head(
        self, x: torch.Tensor, context: torch.Tensor | None = None, select: torch.Tensor | None = None
    ) -> torch.Tensor:
        """(B, L, D) or (B, D) states -> logits (B, L, V) / (B, V), or (S, V) for the `select`ed (B, L) positions.

        The point-token terms (pointer logits, per-axis logits) are summed into one (..., C) block and padded
        onto the LM head's output out of place (an in-place add into a slice would cost a copy of the whole
        (B, L, V) gradient in backward). `select` spares the LM head and the per-axis terms at the other
        positions; the pointer logits are one (B, L, C) batched matmul, computed for all and then selected.
        """
        cfg = self.config
        cells = self._cells_of(context, x.shape[0])
        x = self.norm_f(x)
        pointer = self.pointer.logits(x[:, None] if x.ndim == 2 else x, cells)  # (B, L, C)
        pointer = pointer[:, 0] if x.ndim == 2 else pointer
        if select is not None:
            x = x[select]  # (B, L, D) -> (S, D): only the positions that are scored
            pointer = pointer[select]
        logits = self.lm_head(x)  # (..., Vp)
        nx, ny = self.bev.point_grid
        lx, ly = self.head_xy(x).split([nx, ny], dim=-1)  # (..., nx), (..., ny)
        axes = (ly[..., :, None] + lx[..., None, :]).flatten(-2)  # (..., ny * nx); token = qy * nx + qx
        extra = pointer + axes
        logits = logits + F.pad(extra, (NUM_SPECIAL, cfg.padded_vocab_size - NUM_SPECIAL - extra.shape[-1]))
        return logits[..., : cfg.vocab_size]
