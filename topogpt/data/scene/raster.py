"""Direction raster of a lane graph (TopoGPT section 3.3, after SLEDGE's map raster).

Every pixel that a lane segment passes holds the unit direction (dx, dy) of that segment, i.e.
towards the lane's next point; background pixels are 0. Layout (2, Y, X) float32, channel order
`RasterCh.DX, RasterCh.DY`; the box, the size and the pixel convention are the `BEVGrid`'s
(`topogpt.data.scene.bev`: row index grows with y, ego left; column with x, forward). Where lanes
overlap, the one drawn last (higher lane index, later segment) wins, exactly as sequential OpenCV drawing.

Two backends:
- ``"numpy"`` (default): a digital line per segment, one pixel per major-axis step with the exact
  minor coordinate rounded, generated for all segments of all scenes at once and written with one
  scatter. Endpoints stay continuous (no snapping to pixel centres), so the raster transforms with
  the graph: mirroring, 180-degree turns and whole-pixel shifts of the graph give exactly the
  mirrored / turned / shifted raster, up to measure-zero rounding ties.
- ``"opencv"``: `cv2.line` (LINE_8, thickness 1, 1/256-px sub-pixel endpoints) for every segment and
  channel, a per-segment Python loop kept as the independent cross-check: both put every pixel
  within one pixel of the other's (tests/unit/data/test_raster.py). Speed of both is measured by
  `benchmarks/bench_sample_pipeline.py`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from topogpt.data.scene.bev import PAPER_BEV, BEVGrid
from topogpt.data.scene.lane_graph import LaneGraph
from topogpt.types import RasterCh

Backend = Literal["numpy", "opencv"]


@dataclass(frozen=True)
class Rasterizer:
    """Rasterisation settings; call it on a LaneGraph.

    Args:
        bev: the box and raster size (`topogpt.data.scene.bev.BEVGrid`; the paper's 256 x 160 px over 104 m x 64 m).
        backend: "numpy" (vectorised) or "opencv" (reference).
    """

    bev: BEVGrid = PAPER_BEV
    backend: Backend = "numpy"

    @property
    def height(self) -> int:
        """Y, raster rows."""
        return self.bev.raster_size[0]

    @property
    def width(self) -> int:
        """X, raster columns."""
        return self.bev.raster_size[1]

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

    def _segments(self, lanes: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Pixel start/end (S, 2) float64, unit metric directions (S, 2) and lane index (S,) of the
        non-degenerate segments of (M, K, 2) lanes."""
        m, k = lanes.shape[:2]
        pix = self.bev.to_pixels(lanes.astype(np.float64))  # (M, K, 2)
        d = np.diff(lanes, axis=1).reshape(-1, 2)  # (M*(K-1), 2)
        norm = np.hypot(d[:, 0], d[:, 1])
        ok = norm > 0
        a, b = pix[:, :-1].reshape(-1, 2), pix[:, 1:].reshape(-1, 2)
        lane = np.repeat(np.arange(m), k - 1)
        if not ok.all():
            a, b, d, norm, lane = a[ok], b[ok], d[ok], norm[ok], lane[ok]
        return a, b, d / norm[:, None], lane

    def union(self, union: LaneGraph, n: int) -> np.ndarray:
        """Rasters of the n scenes of a `LaneGraph.union` (its `ids` are scene indices): (n, 2, Y, X)."""
        if self.backend != "numpy":
            return self.batch(union.split(n))
        scene = union.ids if union.ids is not None else np.zeros(union.num_lanes, np.int64)
        return self._draw(union.lanes, scene, n)

    def _numpy(self, graphs: Sequence[LaneGraph]) -> np.ndarray:
        if len({g.num_points for g in graphs}) > 1:  # scenes of different K: one at a time
            return np.concatenate([self._numpy([g]) for g in graphs])
        u = LaneGraph.union(graphs)
        return self._draw(u.lanes, u.ids, len(graphs))

    def _draw(self, lanes: np.ndarray, scene: np.ndarray, bsz: int, chunk: int = 8192) -> np.ndarray:
        """Draw lanes (M, K, 2) of `bsz` scenes (scene (M,) in [0, bsz)) into (bsz, 2, Y, X)."""
        h, w = self.height, self.width
        out = np.zeros(bsz * 2 * h * w, dtype=np.float32)
        if not len(lanes):
            return out.reshape(bsz, 2, h, w)
        a, b, u, lane = self._segments(lanes)
        own = scene[lane] * (2 * h * w)  # flat offset of each segment's scene
        # Segments go in chunks, in drawing order, so the per-sample temporaries stay in cache.
        for lo in range(0, len(a), chunk):
            sl = slice(lo, lo + chunk)
            self._draw_segments(out, a[sl], b[sl], u[sl], own[sl])
        return out.reshape(bsz, 2, h, w)

    def _draw_segments(self, out: np.ndarray, a: np.ndarray, b: np.ndarray, u: np.ndarray, own: np.ndarray) -> None:
        h, w = self.height, self.width
        # One pixel per step along the major axis, from the pixel holding the start to the one holding
        # the end; the minor coordinate is the exact line's, rounded half up. Endpoints stay continuous,
        # so ties have measure zero and the raster transforms with the graph.
        d = b - a  # (S, 2)
        steep = np.abs(d[:, 1]) > np.abs(d[:, 0])  # major axis is rows
        ma, mb = np.where(steep, a[:, 1], a[:, 0]), np.where(steep, b[:, 1], b[:, 0])
        na, nd = np.where(steep, a[:, 0], a[:, 1]), np.where(steep, d[:, 0], d[:, 1])
        dm = mb - ma
        slope = np.divide(nd, dm, out=np.zeros_like(nd), where=dm != 0)
        c0 = np.floor(ma + 0.5).astype(np.int32)
        step = np.floor(mb + 0.5).astype(np.int32) - c0
        n = np.abs(step)
        # Per-segment constants folded so that each sample costs few operations:
        # minor = floor(base + major * slope), base = na - ma * slope + 0.5.
        base = na - ma * slope + 0.5
        seg = np.repeat(np.arange(len(a), dtype=np.int32), n + 1)  # (N,) one sample per major-axis pixel
        k = np.arange(len(seg), dtype=np.int32) - (np.cumsum(n + 1, dtype=np.int32) - (n + 1))[seg]
        major = c0[seg] + np.sign(step)[seg] * k
        minor = np.floor(base[seg] + major * slope[seg]).astype(np.int32)
        st = steep[seg]
        col, row = np.where(st, minor, major), np.where(st, major, minor)
        inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
        seg = seg[inside]
        flat = own[seg] + row[inside] * w + col[inside]
        # Integer-array assignment writes in order, so later segments win as with sequential drawing.
        out[flat + RasterCh.DX * h * w] = u[seg, 0]
        out[flat + RasterCh.DY * h * w] = u[seg, 1]

    def _opencv(self, graph: LaneGraph) -> np.ndarray:
        img = self._empty(1)[0]
        if graph.num_lanes == 0:
            return img
        s, e, u, _ = self._segments(graph.lanes)
        shift = 8  # sub-pixel endpoints, 1/256 px
        s8, e8 = (np.round(p * (1 << shift)).astype(np.int64) for p in (s, e))
        dx, dy = img[RasterCh.DX], img[RasterCh.DY]
        for p, q, (ux, uy) in zip(s8.tolist(), e8.tolist(), u.tolist(), strict=False):
            cv2.line(dx, tuple(p), tuple(q), float(ux), 1, cv2.LINE_8, shift)
            cv2.line(dy, tuple(p), tuple(q), float(uy), 1, cv2.LINE_8, shift)
        return img


_DEFAULT = Rasterizer()


def rasterize(graph: LaneGraph, rasterizer: Rasterizer = _DEFAULT) -> np.ndarray:
    """LaneGraph -> (2, Y, X) float32 direction raster (the paper's box and size by default)."""
    return rasterizer(graph)


def rasterize_batch(graphs: Sequence[LaneGraph], rasterizer: Rasterizer = _DEFAULT) -> np.ndarray:
    """B LaneGraphs -> (B, 2, Y, X) float32."""
    return rasterizer.batch(graphs)


def occupancy(raster: np.ndarray) -> np.ndarray:
    """(..., 2, Y, X) raster -> (..., Y, X) bool, pixels a lane passes."""
    return (raster[..., RasterCh.DX, :, :] != 0) | (raster[..., RasterCh.DY, :, :] != 0)
