"""Map readers: every format -> GlobalMap (see base.py). One file per format."""

from topogpt.data.maps.sources.base import UNKNOWN_MARK, GlobalMap

#: Alias: the map-level lane type.
MapLanes = GlobalMap

__all__ = ["GlobalMap", "MapLanes", "UNKNOWN_MARK", "read_map"]


def read_map(source: str, path, **kwargs) -> list[GlobalMap]:
    """Read one file of a source ('lanelet2', 'av2', 'nuplan', 'waymo') into GlobalMaps.

    Lanelet2 / AV2 files hold one map; a nuPlan map with `logs` gives one map per log; a Waymo
    TFRecord holds one map per scenario. Keyword arguments go to the reader, e.g. for Lanelet2
    `origin=(lat, lon)`, `participant='vehicle'`, `location='de'` (see `read_lanelet2`).
    """
    if source == "lanelet2":
        from topogpt.data.maps.sources.lanelet2 import read_lanelet2

        return [read_lanelet2(path, **kwargs)]
    if source == "av2":
        from topogpt.data.maps.sources.av2 import read_av2

        return [read_av2(path, **kwargs)]
    if source == "nuplan":
        from topogpt.data.maps.sources.nuplan import read_nuplan

        out = read_nuplan(path, **kwargs)
        return out if isinstance(out, list) else [out]
    if source == "waymo":
        from topogpt.data.maps.sources.waymo import read_waymo

        return list(read_waymo(path, **kwargs))
    raise ValueError(f"unknown map source {source!r}; expected lanelet2, av2, nuplan or waymo")
