"""Lanelet2 OSM reader (via the `lanelet2` package).

Loads the map with `UtmProjector(Origin(0, 0))` (the convention of the CARLA towns shipped with
torchdrivesim), takes every lanelet's centerline, its successors from the routing graph
(German vehicle traffic rules, no lane changes; duplicates removed), and its left/right bounds with
their line types (`type`/`subtype` attributes, 'unknown' when absent).

Maps whose `metadata.json` (next to the .osm) says `left_handed_coordinates: true` are mirrored to a
right-handed frame by y -> -y. Point order is kept, so each lanelet keeps its direction of travel
(the centerline's OSM way order). lanelet2 itself reads such maps as if right-handed and inverts
their bounds, and so its routing graph, on loading; this reader therefore orients bounds along the
centerline, assigns left/right by geometry (counted as `swapped_bounds`), and orients routing-graph
links by centerline endpoints.

Lanelet2 maps have no logs, so a GlobalMap from here has no poses (scenes.py samples them).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from topogpt.data.sources.base import UNKNOWN_MARK, GlobalMap

log = logging.getLogger(__name__)


def _line_type(ls) -> str:
    attrs = ls.attributes
    t = attrs["type"] if "type" in attrs else ""
    s = attrs["subtype"] if "subtype" in attrs else ""
    return "_".join(x for x in (t, s) if x) or UNKNOWN_MARK


def _points(ls) -> np.ndarray:
    return np.array([(p.x, p.y) for p in ls], dtype=np.float64).reshape(-1, 2)


def _orient(bound: np.ndarray, center: np.ndarray) -> np.ndarray:
    """Run a bound in the direction of the centerline (lanelet2 may invert bounds on loading)."""
    if len(bound) < 2 or len(center) < 2:
        return bound
    fwd = np.linalg.norm(bound[0] - center[0]) + np.linalg.norm(bound[-1] - center[-1])
    rev = np.linalg.norm(bound[0] - center[-1]) + np.linalg.norm(bound[-1] - center[0])
    return bound[::-1].copy() if rev < fwd else bound


def _same_direction(a: np.ndarray, b: np.ndarray) -> bool:
    """True when polylines a and b run the same way (start near start, end near end)."""
    fwd = np.linalg.norm(a[0] - b[0]) + np.linalg.norm(a[-1] - b[-1])
    rev = np.linalg.norm(a[0] - b[-1]) + np.linalg.norm(a[-1] - b[0])
    return fwd <= rev


def _side(bound: np.ndarray, center: np.ndarray) -> float:
    """Mean signed side of a bound w.r.t. the centerline: > 0 left of the travel direction, < 0 right."""
    if len(bound) < 1 or len(center) < 2:
        return 0.0
    h = center[-1] - center[0]
    d = bound - center.mean(axis=0)
    return float(np.mean(h[0] * d[:, 1] - h[1] * d[:, 0]))


def _orient_links(
    ids: list[int], centers: list[np.ndarray], links: list[set[int]], tol: float, skips: dict[str, int]
) -> list[list[int]]:
    """Successor ids of every lanelet: routing-graph neighbours oriented by the centerlines' endpoints.

    The centerline's point order is the direction of travel (the OSM way order). lanelet2 orients
    its routing graph by the bounds, which it may invert on loading (it does for the left-handed
    CARLA towns); orienting by geometry is right either way.
    """
    index = {i: k for k, i in enumerate(ids)}
    succ: list[list[int]] = [[] for _ in ids]
    unoriented = 0
    for a, nbrs in enumerate(links):
        if len(centers[a]) < 1:
            continue
        for bid in sorted(nbrs):
            b = index[bid]
            if len(centers[b]) < 1:
                continue
            if np.linalg.norm(centers[a][-1] - centers[b][0]) <= tol:
                succ[a].append(bid)
            elif np.linalg.norm(centers[b][-1] - centers[a][0]) > tol:
                unoriented += 1
    if unoriented:
        skips["unoriented_routing_links"] = skips.get("unoriented_routing_links", 0) + unoriented
        log.warning("%d routing-graph links join no centerline end to a start (tolerance %.2f m)", unoriented, tol)
    return succ


def read_metadata(osm_path: str | Path) -> dict:
    """The `metadata.json` next to an .osm file ({} when there is none)."""
    meta = Path(osm_path).with_name("metadata.json")
    if not meta.exists():
        return {}
    try:
        return json.loads(meta.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{meta}: not valid JSON ({e})") from e


def read_lanelet2(
    path: str | Path,
    *,
    name: str | None = None,
    left_handed: bool | None = None,
    origin: tuple[float, float] = (0.0, 0.0),
    link_tol: float = 0.5,
) -> GlobalMap:
    """Read a Lanelet2 .osm map into a GlobalMap.

    Args:
        path: the .osm file.
        name: map name (default: the file stem).
        left_handed: override the `left_handed_coordinates` flag of metadata.json.
        origin: (lat, lon) of the UTM projector origin.
        link_tol: metres; a routing-graph link a-b is the edge a -> b when end(a) and start(b) are
            this close (and b -> a when end(b) and start(a) are).

    Raises:
        FileNotFoundError: no such file.
        ValueError: lanelet2 cannot parse the file (message names it and lanelet2's errors).
    """
    import lanelet2
    from lanelet2.io import Origin
    from lanelet2.projection import UtmProjector

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"Lanelet2 map not found: {path}")
    name = name or path.stem
    meta = read_metadata(path)
    if left_handed is None:
        left_handed = bool(meta.get("left_handed_coordinates", False))
    try:
        lmap, errors = lanelet2.io.loadRobust(str(path), UtmProjector(Origin(*origin)))
    except Exception as e:  # lanelet2 raises its own exception types
        raise ValueError(f"{path}: lanelet2 could not parse the map ({e})") from e
    skips: dict[str, int] = {}
    if errors:
        skips["lanelet2_parse_errors"] = len(errors)
        log.warning("%s: lanelet2 reported %d parse error(s), e.g. %s", path, len(errors), errors[0])
    lanelets = sorted(lmap.laneletLayer, key=lambda ll: ll.id)
    if not lanelets:
        raise ValueError(f"{path}: no lanelets in the map")
    rules = lanelet2.traffic_rules.create(
        lanelet2.traffic_rules.Locations.Germany, lanelet2.traffic_rules.Participants.Vehicle
    )
    graph = lanelet2.routing.RoutingGraph(lmap, rules)
    ids, centers, links, lefts, rights, lmarks, rmarks, inter = [], [], [], [], [], [], [], []
    for ll in lanelets:
        ids.append(ll.id)
        c = _points(ll.centerline)
        # Direction of travel = the file's way order of the lanelet's bounds. lanelet2 may hand the
        # lanelet over inverted (it does for left-handed maps), and then a centerline it computed from
        # the bounds runs backwards; the stored way of the bound tells.
        raw = _points(lmap.lineStringLayer[ll.leftBound.id])
        if len(raw) >= 2 and len(c) >= 2 and not _same_direction(c, raw):
            c = c[::-1].copy()
        centers.append(c)
        links.append({f.id for f in graph.following(ll, False)} | {f.id for f in graph.previous(ll, False)})
        lefts.append(_orient(_points(ll.leftBound), c))
        rights.append(_orient(_points(ll.rightBound), c))
        lmarks.append(_line_type(ll.leftBound))
        rmarks.append(_line_type(ll.rightBound))
        attrs = ll.attributes
        inter.append("is_intersection" in attrs and attrs["is_intersection"] in ("yes", "true", "1"))
    succ = _orient_links(ids, centers, links, link_tol, skips)
    if left_handed:
        flip = np.array([1.0, -1.0])
        centers = [c * flip for c in centers]
        lefts, rights = [b * flip for b in lefts], [b * flip for b in rights]
    # lanelet2 may hand bounds over inverted (left <-> right) on loading; assign sides by geometry.
    swap = [_side(lb, c) < 0 < _side(rb, c) for c, lb, rb in zip(centers, lefts, rights, strict=False)]
    if any(swap):
        skips["swapped_bounds"] = int(sum(swap))
        lefts, rights = (
            [r if w else lb for lb, r, w in zip(lefts, rights, swap, strict=False)],
            [lb if w else r for lb, r, w in zip(lefts, rights, swap, strict=False)],
        )
        lmarks, rmarks = (
            [r if w else lb for lb, r, w in zip(lmarks, rmarks, swap, strict=False)],
            [lb if w else r for lb, r, w in zip(lmarks, rmarks, swap, strict=False)],
        )
    return GlobalMap.build(
        name,
        "lanelet2",
        ids,
        centers,
        succ,
        left=lefts,
        right=rights,
        left_marks=lmarks,
        right_marks=rmarks,
        is_intersection=inter,
        skips=skips,
        where=str(path),
    )
