"""Small shared types: channel indices of the scene raster and the special token ids."""

from enum import IntEnum


class RasterCh(IntEnum):
    """Channels of the (2, Y, X) direction raster: the unit direction towards the next lane point."""

    DX = 0
    DY = 1


class SpecialToken(IntEnum):
    """Special token ids; point tokens follow from `NUM_SPECIAL` on (DESIGN.md vocabulary)."""

    PAD = 0
    SOS = 1
    SEP = 2
    EOS = 3


NUM_SPECIAL = len(SpecialToken)
