"""Small shared types: the channel indices of the scene raster (token ids live in `topogpt.data.scene.bev`)."""

from enum import IntEnum


class RasterCh(IntEnum):
    """Channels of the (2, Y, X) direction raster: the unit direction towards the next lane point."""

    DX = 0
    DY = 1
