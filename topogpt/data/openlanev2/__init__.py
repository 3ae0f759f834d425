"""OpenLane-V2: its format (`format`), the DataModule over its frames (`datamodule`), the export of rendered frames in
its layout (`export`). `from topogpt.data.openlanev2 import OpenLaneV2DataModule` works as it did before the package
was split, without importing the DataModule for the format's users."""

from typing import Any


def __getattr__(name: str) -> Any:
    if name == "OpenLaneV2DataModule":
        from topogpt.data.openlanev2.datamodule import OpenLaneV2DataModule

        return OpenLaneV2DataModule
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
