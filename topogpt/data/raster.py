"""Direction raster of a lane graph (TopoGPT section 3.3, after SLEDGE's map raster).

Every pixel that a lane segment passes holds the unit direction (dx, dy) of that segment, i.e.
towards the lane's next point; background pixels are 0. Layout (2, Y, X) float32, channel order
`RasterCh.DX, RasterCh.DY`; row r covers y in [y0 + r * res_y, y0 + (r + 1) * res_y) (row index grows
with y, ego left), column c covers x likewise (x forward). Where lanes overlap, the one drawn last
(higher lane index, later segment) wins, exactly as sequential OpenCV drawing.

Two backends give the same pixels up to rounding at exact pixel-centre ties:
- ``"opencv"``: `cv2.line` (LINE_8, thickness 1, endpoints rounded to pixel centres) for every
  segment and channel, the reference.
- ``"numpy"`` (default): the same digital lines generated for all segments at once (DDA with one
  sample per major-axis pixel step) and written with one scatter. Measured on 40-lane x 20-point
  scenes: ~0.05 ms per scene against ~3 ms for the per-segment OpenCV loop (`benchmarks/bench_sample_pipeline.py`),
  which is what makes the >= 3,000 scenes/s sample pipeline possible.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from topogpt.data.lane_graph import LaneGraph
from topogpt.types import RasterCh

Backend = Literal["numpy", "opencv"]


@dataclass(frozen=True)
class Rasterizer:
    """Rasterisation settings; call it on a LaneGraph.

    Args:
        x_range: metres covered along x (columns).
        y_range: metres covered along y (rows).
        width: X, columns (DESIGN.md default 256, ~0.41 m/px).
        height: Y, rows (default 160, 0.4 m/px).
        backend: "numpy" (vectorised) or "opencv" (reference).
    """

    x_range: tuple[float, float] = (-52.0, 52.0)
    y_range: tuple[float, float] = (-32.0, 32.0)
    width: int = 256
    height: int = 160
    backend: Backend = "numpy"

    @property
    def resolution(self) -> tuple[float, float]:
        """(metres per column, metres per row)."""
        return (
            (self.x_range[1] - self.x_range[0]) / self.width,
            (self.y_range[1] - self.y_range[0]) / self.height,
        )

    def to_pixels(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) metres -> (..., 2) continuous (col, row), pixel centres at integers."""
        rx, ry = self.resolution
        col = (xy[..., 0] - self.x_range[0]) / rx - 0.5
        row = (xy[..., 1] - self.y_range[0]) / ry - 0.5
        return np.stack([col, row], axis=-1)

    def snap(self, pix: np.ndarray) -> np.ndarray:
        """(..., 2) continuous pixel coordinates -> nearest pixel centres (int64).

        A point on the range's far border (x = x_range[1]) falls on the edge of the last pixel and
        belongs to it, not to the pixel beyond the image.
        """
        out = np.floor(pix + 0.5).astype(np.int64)
        limit = np.array([self.width - 1, self.height - 1])
        on_border = (out == limit + 1) & (pix <= limit + 0.5)
        return np.where(on_border, limit, out)

    def __call__(self, graph: LaneGraph) -> np.ndarray:
        """LaneGraph -> (2, Y, X) float32 raster."""
        return self.batch([graph])[0]

    def batch(self, graphs: Sequence[LaneGraph]) -> np.ndarray:
        """B LaneGraphs -> (B, 2, Y, X) float32 rasters."""
        if self.backend == "opencv":
            return np.stack([self._opencv(g) for g in graphs]) if graphs else self._empty(0)
        if self.backend != "numpy":
            raise ValueError(f"Rasterizer: unknown backend {self.backend!r} (numpy | opencv)")
        return self._numpy(graphs)

    def _empty(self, b: int) -> np.ndarray:
        return np.zeros((b, 2, self.height, self.width), dtype=np.float32)

    def _segments(self, graph: LaneGraph) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Snapped pixel start/end (S, 2) int64 and unit metric directions (S, 2) of non-degenerate segments."""
        lanes = graph.lanes
        pix = self.snap(self.to_pixels(lanes.astype(np.float64)))  # (M, K, 2)
        d = np.diff(lanes, axis=1).reshape(-1, 2)  # (M*(K-1), 2)
        norm = np.sqrt((d * d).sum(axis=1))
        ok = norm > 0
        a, b = pix[:, :-1].reshape(-1, 2), pix[:, 1:].reshape(-1, 2)
        if not ok.all():
            a, b, d, norm = a[ok], b[ok], d[ok], norm[ok]
        return a, b, d / norm[:, None]

    def _numpy(self, graphs: Sequence[LaneGraph]) -> np.ndarray:
        bsz, h, w = len(graphs), self.height, self.width
        out = np.zeros(bsz * 2 * h * w, dtype=np.float32)
        parts = [(i, *self._segments(g)) for i, g in enumerate(graphs) if g.num_lanes]  # all segments of a scene
        if parts:
            own = np.concatenate([np.full(len(p[1]), p[0], dtype=np.int64) for p in parts])
            s, e, u = (np.concatenate([p[j] for p in parts]) for j in (1, 2, 3))
            # Endpoints snap to pixel centres first, as OpenCV does; then one pixel per major-axis step.
            # The minor-axis offset k * d / n is rounded to nearest with OpenCV's Bresenham tie rule:
            # lines run left to right and ties round towards the start. (k * d / n is an exact half
            # exactly when it is one in float64, so the float rounding below is exact.)
            a, b = s, e
            swap = b[:, 0] < a[:, 0]
            a[swap], b[swap] = b[swap], a[swap].copy()
            d = b - a  # (S, 2)
            steep = np.abs(d[:, 1]) > np.abs(d[:, 0])  # major axis is rows
            n = np.maximum(np.where(steep, np.abs(d[:, 1]), d[:, 0]), 1)  # (S,) pixel steps
            seg = np.repeat(np.arange(len(a)), n + 1)  # (N,) one sample per step, both ends
            first = np.cumsum(n + 1) - (n + 1)
            k = np.arange(len(seg)) - first[seg]  # (N,)
            st = steep[seg]
            d_major = np.where(st, d[seg, 1], d[seg, 0])
            d_minor = np.where(st, d[seg, 0], d[seg, 1]).astype(np.float64)
            v = k * d_minor / n[seg]
            minor = np.where(d_minor > 0, np.ceil(v - 0.5), np.floor(v + 0.5)).astype(np.int64)
            major = np.sign(d_major) * k
            col = a[seg, 0] + np.where(st, minor, major)
            row = a[seg, 1] + np.where(st, major, minor)
            inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
            seg = seg[inside]
            flat = own[seg] * (2 * h * w) + row[inside] * w + col[inside]
            # Integer-array assignment writes in order, so later segments win as with sequential drawing.
            out[flat + RasterCh.DX * h * w] = u[seg, 0]
            out[flat + RasterCh.DY * h * w] = u[seg, 1]
        return out.reshape(bsz, 2, h, w)

    def _opencv(self, graph: LaneGraph) -> np.ndarray:
        img = self._empty(1)[0]
        if graph.num_lanes == 0:
            return img
        s, e, u = self._segments(graph)
        dx, dy = img[RasterCh.DX], img[RasterCh.DY]
        for p, q, (ux, uy) in zip(s.tolist(), e.tolist(), u.tolist()):
            cv2.line(dx, tuple(p), tuple(q), float(ux), 1, cv2.LINE_8)
            cv2.line(dy, tuple(p), tuple(q), float(uy), 1, cv2.LINE_8)
        return img


_DEFAULT = Rasterizer()


def rasterize(graph: LaneGraph, rasterizer: Rasterizer = _DEFAULT) -> np.ndarray:
    """LaneGraph -> (2, Y, X) float32 direction raster with the DESIGN.md defaults."""
    return rasterizer(graph)


def rasterize_batch(graphs: Sequence[LaneGraph], rasterizer: Rasterizer = _DEFAULT) -> np.ndarray:
    """B LaneGraphs -> (B, 2, Y, X) float32."""
    return rasterizer.batch(graphs)


def occupancy(raster: np.ndarray) -> np.ndarray:
    """(..., 2, Y, X) raster -> (..., Y, X) bool, pixels a lane passes."""
    return (raster[..., RasterCh.DX, :, :] != 0) | (raster[..., RasterCh.DY, :, :] != 0)
