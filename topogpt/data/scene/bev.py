"""The geometry of a scene, in one place: the BEV box, its raster, the point grid and the token layout.

Everything that turns metres into pixels, bins or token ids takes a `BEVGrid` (the tokenizer, the raster,
scene cropping and augmentation, drawing, the renderer's ground texture (`RenderConfig.bev`), the point-level
metrics (`PointLevelConfig.bev`), the model's point heads, decoding constraints and the losses).
A DataModule builds one from its config and the CLI links the same settings to the model, so tokens,
raster and model cannot disagree about the box.

Box: x in `x_range` (forward), y in `y_range` (left), metres, ego frame. The paper's box is x in
[-52, 52] m, y in [-32, 32] m; its raster 256 x 160 px (~0.4 m/px); 64 x 64 point bins.

Raster: `raster_size` = (Y, X) = (rows, columns); row r covers y in [y0 + r * res_y, y0 + (r + 1) * res_y)
(the row index grows with y), column c covers x likewise.

Point grid: the paper's quantisation Q(v, vmax) = floor(v / vmax * (N_bins - 1)) + 1 on each axis, with
coordinates shifted so the box starts at 0; bin q = Q - 1 in [0, N_bins - 1]. A bin decodes to its centre
(q + 0.5) * bin_size, the last bin (which the floor rule reaches only at v = vmax) to vmax, so the error
per axis is at most half a bin. Cell index = qy * n_bins_x + qx.

Token layout: PAD 0, SOS 1, SEP 2, EOS 3 (`SpecialToken`), then one point token per cell,
`NUM_SPECIAL + cell`. A sequence is ``<SOS> (<SEP> p p p p)* <EOS> <PAD>*``: `LANE_TOKENS` = 5 tokens per
lane, a SEP and four point tokens whose order is the tokenizer's `point_order` (`POINT_ORDERS`).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np
import torch


class SpecialToken(IntEnum):
    """Special token ids; point tokens follow from `NUM_SPECIAL` on."""

    PAD = 0
    SOS = 1
    SEP = 2
    EOS = 3


NUM_SPECIAL = len(SpecialToken)
LANE_TOKENS = 5
"""Tokens per lane: its SEP and its four point tokens."""

#: Order of a lane's four point tokens: which of the points p0..p3 stands in each slot. "paper": p0 p1 p2 p3;
#: "ends_first": p0 p3 p1 p2 (start, end, then the inner points; our option).
POINT_ORDERS: dict[str, tuple[int, int, int, int]] = {"paper": (0, 1, 2, 3), "ends_first": (0, 3, 1, 2)}


def max_length(max_lanes: int) -> int:
    """Longest sequence of `max_lanes` lanes: SOS + 5 per lane + EOS."""
    return 2 + LANE_TOKENS * int(max_lanes)


def lane_groups(x):
    """(B, T) per-token values of grammar-conform sequences (numpy or torch) -> (B, M, 5): lane m's SEP and its
    four point tokens at [:, m], M = (T - 2) // 5 (>= 0). Where [:, m, 0] is not SEP the row has fewer lanes."""
    m = max((x.shape[1] - 2) // LANE_TOKENS, 0)
    return x[:, 1 : 1 + LANE_TOKENS * m].reshape(x.shape[0], m, LANE_TOKENS)


@dataclass(frozen=True)
class BEVGrid:
    """The BEV box, its raster and its point grid.

    Args:
        x_range: metres covered along x (forward; raster columns).
        y_range: metres covered along y (left; raster rows).
        raster_size: (Y, X) raster pixels, rows x columns.
        n_bins_x: point bins along x (paper: 64).
        n_bins_y: point bins along y (paper: 64).
    """

    x_range: tuple[float, float] = (-52.0, 52.0)
    y_range: tuple[float, float] = (-32.0, 32.0)
    raster_size: tuple[int, int] = (160, 256)
    n_bins_x: int = 64
    n_bins_y: int = 64

    def __post_init__(self) -> None:
        set_ = object.__setattr__  # frozen: normalise the (possibly list) inputs once
        set_(self, "x_range", tuple(float(v) for v in self.x_range))
        set_(self, "y_range", tuple(float(v) for v in self.y_range))
        set_(self, "raster_size", tuple(int(v) for v in self.raster_size))
        set_(self, "n_bins_x", int(self.n_bins_x))
        set_(self, "n_bins_y", int(self.n_bins_y))
        if (
            len(self.x_range) != 2
            or len(self.y_range) != 2
            or not (self.x_range[1] > self.x_range[0] and self.y_range[1] > self.y_range[0])
        ):
            raise ValueError(f"BEVGrid: empty or malformed box x_range={self.x_range} y_range={self.y_range}")
        if len(self.raster_size) != 2 or min(self.raster_size) < 1:
            raise ValueError(f"BEVGrid: raster_size must be (Y, X) >= 1 pixels, got {self.raster_size}")
        if self.n_bins_x < 2 or self.n_bins_y < 2:
            raise ValueError(f"BEVGrid: need >= 2 bins per axis, got n_bins_x={self.n_bins_x} n_bins_y={self.n_bins_y}")

    @classmethod
    def coerce(cls, value: BEVGrid | dict) -> BEVGrid:
        """A BEVGrid from itself or from its fields as a dict (hyper-parameters, YAML)."""
        return value if isinstance(value, cls) else cls(**value)

    # ------------------------------------------------------------------ box and raster
    @property
    def lo(self) -> np.ndarray:
        """(2,) lower corner (x0, y0), metres."""
        return np.array([self.x_range[0], self.y_range[0]])

    @property
    def span(self) -> np.ndarray:
        """(2,) extent (x1 - x0, y1 - y0), metres."""
        return np.array([self.x_range[1] - self.x_range[0], self.y_range[1] - self.y_range[0]])

    @property
    def resolution(self) -> tuple[float, float]:
        """(metres per column, metres per row) of the raster."""
        rows, cols = self.raster_size
        return (self.x_range[1] - self.x_range[0]) / cols, (self.y_range[1] - self.y_range[0]) / rows

    def to_pixels(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) metres -> (..., 2) continuous raster (col, row), pixel centres at integers."""
        rx, ry = self.resolution
        col = (xy[..., 0] - self.x_range[0]) / rx - 0.5
        row = (xy[..., 1] - self.y_range[0]) / ry - 0.5
        return np.stack([col, row], axis=-1)

    def border_gap(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) metres -> (...) distance to the nearest side of the box (negative outside)."""
        x, y = np.asarray(xy, np.float64)[..., 0], np.asarray(xy, np.float64)[..., 1]
        (x0, x1), (y0, y1) = self.x_range, self.y_range
        return np.minimum(np.minimum(x - x0, x1 - x), np.minimum(y - y0, y1 - y))

    # ------------------------------------------------------------------ point grid
    @property
    def point_grid(self) -> tuple[int, int]:
        """(n_bins_x, n_bins_y)."""
        return self.n_bins_x, self.n_bins_y

    @property
    def num_cells(self) -> int:
        """Point cells: n_bins_x * n_bins_y."""
        return self.n_bins_x * self.n_bins_y

    @property
    def vocab_size(self) -> int:
        """Token ids: the special tokens plus one per cell."""
        return NUM_SPECIAL + self.num_cells

    @property
    def bin_size(self) -> np.ndarray:
        """(2,) bin width per axis, metres: vmax / (N_bins - 1)."""
        return self.span / (np.array(self.point_grid) - 1)

    def quantize(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(..., 2) metres -> (..., 2) int64 bins q in [0, N - 1] and (..., 2) bool: the coordinate was clipped."""
        v = (np.asarray(xy, dtype=np.float64) - self.lo) / self.span  # in [0, 1] inside the box
        outside = (v < 0) | (v > 1)
        q = np.floor(np.clip(v, 0.0, 1.0) * (np.array(self.point_grid) - 1)).astype(np.int64)
        return q, outside

    def dequantize(self, q: np.ndarray) -> np.ndarray:
        """(..., 2) bins -> (..., 2) bin-centre coordinates, metres (the last bin -> the box's end)."""
        return np.minimum((q + 0.5) * self.bin_size, self.span) + self.lo

    def bins_to_tokens(self, q: np.ndarray) -> np.ndarray:
        """(..., 2) bins -> (...) point-token ids."""
        return self.bins_to_ids(q[..., 0], q[..., 1])

    def tokens_to_bins(self, tokens: np.ndarray) -> np.ndarray:
        """(...) point-token ids -> (..., 2) bins (qx, qy)."""
        return np.stack(self.cell_bins(np.asarray(tokens, dtype=np.int64) - NUM_SPECIAL), axis=-1)

    def tokens_to_points(self, tokens: np.ndarray) -> np.ndarray:
        """(...) point-token ids -> (..., 2) bin-centre coordinates, metres."""
        return self.dequantize(self.tokens_to_bins(tokens))

    def cell_bins(self, cell):
        """(...) cell indices (numpy or torch) -> their bins (qx, qy), each (...)."""
        return cell % self.n_bins_x, cell // self.n_bins_x

    def bins_to_ids(self, qx, qy):
        """Bins (qx, qy) (numpy or torch, broadcast) -> (...) point-token ids."""
        return NUM_SPECIAL + qy * self.n_bins_x + qx

    def token_cells(self, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(...) token ids -> (...) cell index qy * nx + qx (clipped into the grid) and (...) is-a-point mask."""
        cell = tokens - NUM_SPECIAL
        point = (cell >= 0) & (cell < self.num_cells)
        return cell.clip(0, self.num_cells - 1), point

    def centres_for_grid_sample(self, device=None, dtype=torch.float32) -> torch.Tensor:
        """(1, ny, nx, 2) `F.grid_sample` coordinates (x, y in [-1, 1], align_corners=False) of the bin centres:
        bin q's centre as a fraction of the box is min((q + 0.5) / (N - 1), 1), the `dequantize` rule."""

        def axis(n: int) -> torch.Tensor:
            return (((torch.arange(n, device=device, dtype=dtype) + 0.5) / (n - 1)).clamp(max=1.0)) * 2 - 1

        gy, gx = torch.meshgrid(axis(self.n_bins_y), axis(self.n_bins_x), indexing="ij")
        return torch.stack([gx, gy], dim=-1)[None]


PAPER_BEV = BEVGrid()
"""The paper's box, raster and bins (every default in the project is this one)."""


@dataclass
class OnGrid:
    """The base of a config that holds a `bev: BEVGrid` (the box's one owner; a dict of its fields is taken too) and
    reads its box through it: `x_range`, `y_range` (read-only; a config never copies the grid's fields)."""

    bev: BEVGrid = PAPER_BEV

    def __post_init__(self) -> None:
        self.bev = BEVGrid.coerce(self.bev)

    @property
    def x_range(self) -> tuple[float, float]:
        """The box along x (forward), metres: `bev.x_range`."""
        return self.bev.x_range

    @property
    def y_range(self) -> tuple[float, float]:
        """The box along y (left), metres: `bev.y_range`."""
        return self.bev.y_range
