"""What the renderer draws and how: `RoadScene` (one scene's lanes, edges and boundaries), `RenderConfig`
(the box, the texture's resolution, the looks and their randomisation) and the ground texture's frame
(texel (row, col) centred on y0 + (row + 0.5) res, x0 + (col + 0.5) res, as the scene raster lays out y
and x; `to_texels`, `texel_to_ground`). `topogpt.data.cameras.render` draws with them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from topogpt.data.scene.bev import PAPER_BEV, BEVGrid, OnGrid

_SHIFT = 4  # cv2 fixed-point bits for sub-texel drawing
_ONE = 1 << _SHIFT


@dataclass
class RoadScene:
    """What is drawn: one scene in the ego frame (metres).

    Args:
        lanes: (M, K, 2) centerlines along the travel direction.
        edges: (E, 2) (predecessor, successor) lane indices.
        bounds: boundary parts (points (n >= 2, 2) along the travel direction, side "left" / "right",
            the index of its lane or -1, the source's mark type); None: offset the centerlines.
        is_intersection: (M,) lanes inside a junction, if the source flags them (else inferred).
    """

    lanes: np.ndarray
    edges: np.ndarray
    bounds: list[tuple[np.ndarray, str, int, str]] | None = None
    is_intersection: np.ndarray | None = None


@dataclass
class RenderConfig(OnGrid):
    """Appearance and randomisation of rendered frames (defaults: a CPU main job's 1/8-scale cameras)."""

    #: The box the ground texture covers (a `BEVGrid`, or its fields as a dict; only its x_range and y_range
    #: matter here). A DataModule puts its own in (`SensorConfig`).
    bev: BEVGrid = PAPER_BEV
    #: Texture metres per texel.
    res: float = 0.125
    #: Lane width for the road surface, the inferred boundaries and the inference offsets, metres.
    lane_width: float = 3.6
    #: Marking width, metres; dash length and gap, metres; stop-line width, metres.
    mark_width: float = 0.15
    dash: tuple[float, float] = (3.0, 6.0)
    stop_line_width: float = 0.4
    #: Boundary sampling step for the mark inference and the dashes, metres.
    step: float = 1.0
    #: Vehicles per frame, drawn uniformly from this range (inclusive); none within `ego_clearance` m.
    vehicles: tuple[int, int] = (0, 8)
    ego_clearance: float = 6.0
    #: Photometric variety: global brightness (multiplicative, +-), per-camera exposure (+-), white
    #: balance per channel (+-); texture noise amplitude (grey levels).
    brightness: float = 0.25
    exposure: float = 0.1
    white_balance: float = 0.06
    noise: float = 8.0

    @property
    def texture_shape(self) -> tuple[int, int]:
        """(rows, cols) of the ground texture: rows along y, columns along x."""
        (x0, x1), (y0, y1) = self.x_range, self.y_range
        return int(round((y1 - y0) / self.res)), int(round((x1 - x0) / self.res))


# ------------------------------------------------------------------------------------ texels
def texel_to_ground(cfg: RenderConfig) -> np.ndarray:
    """(3, 3) texture (col, row, 1) -> ground (x, y, 1): texel centres at x0 + (col + 0.5) res."""
    r, x0, y0 = cfg.res, cfg.x_range[0], cfg.y_range[0]
    return np.array([[r, 0.0, x0 + 0.5 * r], [0.0, r, y0 + 0.5 * r], [0.0, 0.0, 1.0]])


def to_texels(xy: np.ndarray, cfg: RenderConfig) -> np.ndarray:
    """Ground points (..., 2) -> texture (col, row), floating (texel centres at integers)."""
    return np.stack([(xy[..., 0] - cfg.x_range[0]) / cfg.res - 0.5, (xy[..., 1] - cfg.y_range[0]) / cfg.res - 0.5], -1)


def _fixed(xy: np.ndarray, cfg: RenderConfig) -> np.ndarray:
    return np.round(to_texels(xy, cfg) * _ONE).astype(np.int32)
