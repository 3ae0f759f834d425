"""Scene context encoder (TopoGPT section 3.3): direction raster -> scene tokens for the ALST prefix.

A small CNN downsamples the (2, Y, X) raster by 2 ** len(encoder_channels) (16 by default), the
feature map is flattened row-major, projected to the ALST width D by a Linear layer and normalised
by LayerNorm (the paper's vision-language style alignment). The token grid (rows, cols) goes with the
tokens so that M-RoPE can place token (i, j) at (t=0, h=i, w=j).

Condition dropout: samples flagged `null_condition` get a learned null-token sequence instead of
their encoded raster (classifier-free-guidance style), so "no condition" is a state the model knows
rather than the encoding of an all-zero raster.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from topogpt.config import ModelConfig


def _groups(c: int) -> int:
    """GroupNorm groups: up to 8, dividing c."""
    for g in (8, 4, 2):
        if c % g == 0:
            return g
    return 1


class DownBlock(nn.Module):
    """Conv 3x3 stride 2 -> GN -> SiLU -> Conv 3x3 -> GN, plus a strided 1x1 shortcut, then SiLU."""

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride=2, padding=1, bias=False)
        self.norm1 = nn.GroupNorm(_groups(c_out), c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, padding=1, bias=False)
        self.norm2 = nn.GroupNorm(_groups(c_out), c_out)
        self.skip = nn.Conv2d(c_in, c_out, 1, stride=2, bias=False)
        self.act = nn.SiLU()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.act(self.norm1(self.conv1(x)))  # (B, Ci, Y, X) -> (B, Co, Y/2, X/2)
        h = self.norm2(self.conv2(h))
        return self.act(h + self.skip(x))  # (B, Co, Y/2, X/2)


class SceneEncoder(nn.Module):
    """CNN + Linear + LayerNorm: (B, 2, Y, X) raster -> (B, N, D) scene tokens, N = rows * cols."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        chans = (config.raster_channels, *config.encoder_channels)
        self.cnn = nn.Sequential(*[DownBlock(a, b) for a, b in zip(chans[:-1], chans[1:], strict=False)])
        self.proj = nn.Linear(chans[-1], config.n_embd)
        self.norm = nn.LayerNorm(config.n_embd)
        self.null_tokens = nn.Parameter(torch.zeros(config.n_scene_tokens, config.n_embd))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Kaiming for convs, ALST-std normal for the projection and the null tokens."""
        for m in self.cnn.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, nonlinearity="relu")
        nn.init.normal_(self.proj.weight, std=self.config.init_std)
        nn.init.zeros_(self.proj.bias)
        nn.init.normal_(self.null_tokens, std=self.config.init_std)

    @property
    def grid(self) -> tuple[int, int]:
        """(rows, cols) of the scene-token grid."""
        return self.config.scene_grid

    def forward(
        self, raster: torch.Tensor, null_condition: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, tuple[int, int]]:
        """Encode a batch of rasters.

        Args:
            raster: (B, C=2, Y, X) float direction raster (`topogpt.data.scene.raster`).
            null_condition: optional (B,) bool; True rows get the learned null tokens.

        Returns:
            (B, N, D) scene tokens (row-major over the grid) and the grid (rows, cols).
        """
        # B batch, C channels, Y/X raster pixels, N scene tokens = rows * cols, D width
        cfg = self.config
        if raster.ndim != 4 or raster.shape[1] != cfg.raster_channels or tuple(raster.shape[2:]) != cfg.raster_size:
            raise ValueError(
                f"SceneEncoder: raster must be (B, {cfg.raster_channels}, {cfg.raster_size[0]}, {cfg.raster_size[1]}),"
                f" got {tuple(raster.shape)}"
            )
        f = self.cnn(raster)  # (B, C, Y, X) -> (B, Cf, rows, cols)
        x = f.flatten(2).transpose(1, 2)  # (B, Cf, rows, cols) -> (B, N, Cf)
        x = self.norm(self.proj(x))  # (B, N, Cf) -> (B, N, D)
        if null_condition is not None:
            if null_condition.shape != (raster.shape[0],):
                raise ValueError(
                    f"SceneEncoder: null_condition must be ({raster.shape[0]},), got {tuple(null_condition.shape)}"
                )
            null = self.null_tokens.to(x.dtype).expand_as(x)
            x = torch.where(null_condition.to(torch.bool)[:, None, None], null, x)
        return x, self.grid

    def null(self, batch_size: int) -> tuple[torch.Tensor, tuple[int, int]]:
        """(B, N, D) null-condition tokens (sampling from the unconditional prior) and the grid."""
        return self.null_tokens[None].expand(batch_size, -1, -1), self.grid
