"""Lane heights for the fine-tuned model's 2-D lanes (docs/finetune.md, "Heights"): a constant road height, or a
height map on the BEV features.

    cfg = HeightConfig(mode="head", value=-0.33)
    head = HeightHead(bev, channels, cfg.value) if cfg.mode == "head" else None
    graph = lift_lanes(graph, head, cfg.value, bev_map)     # lanes (M, K, 2) -> z (M, K)

The head's L1 loss against the GT lanes' z is `topogpt.losses.height_loss`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
import torch.nn as nn

from topogpt.data.scene.bev import BEVGrid
from topogpt.data.scene.lane_graph import LaneGraph
from topogpt.models.bev_encoder import sample_features


@dataclass(frozen=True)
class HeightConfig:
    """How predicted lanes get z.

    Args:
        mode: "constant" (z = value) or "head" (a height map on the BEV features, trained on the GT lanes' z).
        value: metres, the constant (and the head's output offset: it predicts z - value).
        weight: of the head's L1 loss.
    """

    mode: Literal["constant", "head"] = "constant"
    value: float = 0.0
    weight: float = 1.0

    def __post_init__(self) -> None:
        if self.mode not in ("constant", "head"):
            raise ValueError(f"HeightConfig: mode must be 'constant' or 'head', got {self.mode!r}")


class HeightHead(nn.Module):
    """Lane heights from the BEV map: a 1x1 conv to a (B, 1, Y, X) height map (metres, ego frame, around
    `offset`), sampled bilinearly at ego points. Zero-initialised: it starts at z = offset everywhere.

    Args:
        bev: the box the BEV map covers (cell (r, c) centred at x_lo + (c + 0.5) dx, y_lo + (r + 0.5) dy).
        channels: C of the BEV map.
        offset: metres, the starting height (the road in the ego frame).
    """

    def __init__(self, bev: BEVGrid, channels: int, offset: float = 0.0) -> None:
        super().__init__()
        self.bev, self.offset = BEVGrid.coerce(bev), float(offset)
        self.conv = nn.Conv2d(channels, 1, 1)
        nn.init.zeros_(self.conv.weight)
        nn.init.zeros_(self.conv.bias)

    def forward(self, bev: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
        """(B, C, Y, X) BEV map, (B, P, 2) ego points (metres) -> (B, P) heights."""
        zmap = self.conv(bev.to(self.conv.weight.dtype))  # (B, C, Y, X) -> (B, 1, Y, X)
        (x0, x1), (y0, y1) = self.bev.x_range, self.bev.y_range
        ny, nx = zmap.shape[-2:]
        xy = xy.float()
        u = (xy[..., 0] - x0) / (x1 - x0) * nx - 0.5
        v = (xy[..., 1] - y0) / (y1 - y0) * ny - 0.5
        z = sample_features(zmap.float(), torch.stack([u, v], dim=-1))  # (B, 1, P)
        return z[:, 0] + self.offset


def lift_lanes(g: LaneGraph, head: HeightHead | None, value: float, bev: torch.Tensor) -> LaneGraph:
    """A decoded graph with z: `value` everywhere without a head (or lanes), else the head's map at its points.

    Args:
        g: the decoded graph (lanes (M, K, 2)).
        head: the height head, or None (`mode: constant`).
        value: metres, the constant height.
        bev: (1, C, Y, X) the frame's BEV map.
    """
    if head is None or g.num_lanes == 0:
        z = np.full(g.lanes.shape[:2], value, np.float32)
    else:
        xy = torch.from_numpy(g.lanes.reshape(1, -1, 2)).to(bev.device)
        z = head(bev, xy)[0].float().cpu().numpy().reshape(g.lanes.shape[:2])
    return g.replace(z=z)
