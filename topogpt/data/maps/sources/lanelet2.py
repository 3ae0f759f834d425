"""Lanelet2 OSM reader: lanes, directions and successors as lanelet2 itself defines them.

Reading a map takes four steps:

1. **Parse and check the OSM XML** (lanelet2_osm.py; one expat pass, before lanelet2 sees the file): every node has a
   numeric id, lat and lon; every `nd` of a way names a node of the file; every lanelet relation has
   exactly one `left` and one `right` way member (and at most one `centerline`); every member of a
   relation (bounds, centerline, regulatory elements, their parameters) names an element of the
   file. A violation raises ValueError naming the file, the lanelet / relation / way and the missing
   id: lanelet2 turns such references into empty dummies and its RoutingGraph then crashes the
   process (segfault).
2. **Origin and handedness, properties of the map.** The UTM projector's origin (lat, lon) is the
   `origin` argument, else metadata.json's `lanelet_map_origin` or `origin` (next to the .osm), else
   (0, 0) with a warning. Nodes farther than `FAR_FROM_ORIGIN_M` from the origin give a warning with
   the projection's scale error and rotation measured at the map's centre; nodes the projector
   cannot map into the origin's UTM zone raise ValueError. Maps whose metadata.json says
   `left_handed_coordinates: true` (the CARLA towns) are mirrored, y -> -y in the projected frame,
   before lanelet2 reads them (for CARLA's origin (0, 0) that is lat -> -lat), so that lanelet2
   reads a right-handed map natively.
3. **lanelet2 builds the map and its RoutingGraph** for one traffic participant (`participant`,
   vehicle by default) under the traffic rules of `location` (Germany, lanelet2's only one).
   lanelet2 orients a lanelet by which way is its left and which its right bound
   (`geometry::align`), whatever order the ways are stored in; a bound shared by two lanelets is
   stored in one order for both.
4. **Lanes.** Each lanelet the participant may use (`rules.canPass(ll)`) gives a lane along
   lanelet2's orientation; a lanelet it may also use inverted (`rules.canPass(ll.invert())`: for
   vehicles only with `one_way=no`, lanelet2's default being one way) gives a second lane, the
   lanelet driven the other way. Lane ids: the lanelet id for the lanelet as lanelet2 orients it,
   `inverted_lane_id(id)` (= -id when every lanelet id of the map is positive, else
   id + INVERTED_ID_OFFSET) for the inverted one. Successors are the routing graph's
   `following(lanelet, withLaneChanges=False)`, inverted lanelets included (a link lanelet2 lists
   twice is kept once and counted, `duplicate_routing_links`). Lanelets the participant
   may not use (crosswalks, walkways, bicycle lanes, rail ...) are skipped and counted
   (`not_passable_<participant>`). Bounds and centerline (the stored `centerline` way, else the one
   lanelet2 computes) come as lanelet2 orients them; a stored centerline running against its
   lanelet's bounds is turned round and counted (`reversed_centerlines`). Coordinates are
   lanelet2's projected points.

Lane neighbours (the routing graph's left/right relations) are not read: GlobalMap has no field for
them. Lanelet2 maps have no logs, so a GlobalMap from here has no poses (scenes.py samples them).
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
import tempfile
from pathlib import Path

import numpy as np

from topogpt.data.maps.sources.base import UNKNOWN_MARK, GlobalMap, _count
from topogpt.data.maps.sources.lanelet2_osm import OsmFile, check_references, parse_osm

log = logging.getLogger(__name__)

#: Nodes farther than this from the projection origin get a warning (metres).
FAR_FROM_ORIGIN_M = 50_000.0
#: Inverted-lanelet lane ids when the map has lanelet ids <= 0 (then -id could collide).
INVERTED_ID_OFFSET = 1 << 62
_WGS84_A = 6378137.0
_WGS84_E2 = 6.69437999014e-3


# ---------------------------------------------------------------------------- origin
def read_metadata(osm_path: str | Path) -> dict:
    """The `metadata.json` next to an .osm file ({} when there is none)."""
    meta = Path(osm_path).with_name("metadata.json")
    if not meta.exists():
        return {}
    try:
        out = json.loads(meta.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{meta}: not valid JSON ({e})") from e
    if not isinstance(out, dict):
        raise ValueError(f"{meta}: expected a JSON object, got {type(out).__name__}")
    return out


def _latlon(v, where: str) -> tuple[float, float]:
    if isinstance(v, dict):
        v = (v.get("lat"), v.get("lon"))
    try:
        lat, lon = (float(x) for x in v)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: expected (lat, lon) numbers, got {v!r}") from None
    if not (math.isfinite(lat) and math.isfinite(lon) and abs(lat) <= 90 and abs(lon) <= 180):
        raise ValueError(f"{where}: ({lat}, {lon}) is not a valid (lat, lon)")
    return lat, lon


def resolve_origin(path: Path, origin, meta: dict) -> tuple[float, float]:
    """The projector origin: the argument, else metadata.json's, else (0, 0) with a warning."""
    if origin is not None:
        return _latlon(origin, f"{path}: origin")
    for key in ("lanelet_map_origin", "origin"):
        if meta.get(key) is not None:
            return _latlon(meta[key], f"{path.with_name('metadata.json')}: field {key!r}")
    log.warning(
        "%s: no projection origin given (argument `origin`, metadata.json `lanelet_map_origin`); using (0, 0)", path
    )
    return 0.0, 0.0


def check_origin(path: Path, osm: OsmFile, origin: tuple[float, float], projector) -> None:
    """Warn when nodes lie far from the origin; raise when the projector cannot map them."""
    from lanelet2.core import GPSPoint

    if not len(osm.lat):
        return
    lat0, lon0 = origin
    dlon = (osm.lon - lon0 + 180.0) % 360.0 - 180.0
    r = _WGS84_A
    dist = r * np.hypot(np.radians(osm.lat - lat0), np.radians(dlon) * math.cos(math.radians(lat0)))
    for la in (osm.lat.min(), osm.lat.max()):
        for lo in (osm.lon.min(), osm.lon.max()):
            try:
                projector.forward(GPSPoint(float(la), float(lo), 0.0))
            except RuntimeError as e:
                raise ValueError(
                    f"{path}: nodes at (lat {la:.5f}, lon {lo:.5f}) cannot be projected with the UTM projector "
                    f"of origin {origin} ({e}); give the map's origin (argument `origin`, prepare config `origin`, "
                    "metadata.json `lanelet_map_origin`)"
                ) from None
    far = float(dist.max())
    if far > FAR_FROM_ORIGIN_M:
        scale, rot = _distortion(projector, float(np.median(osm.lat)), float(np.median(osm.lon)))
        log.warning(
            "%s: nodes lie up to %.0f km from the projection origin %s: at the map's centre the projection's "
            "scale is off by %.3f %% and north is rotated by %.2f deg. Give the map's origin (argument `origin`, "
            "prepare config `origin`, metadata.json `lanelet_map_origin`).",
            path,
            far / 1000,
            origin,
            100 * scale,
            rot,
        )


def _distortion(projector, lat: float, lon: float) -> tuple[float, float]:
    """(scale error, rotation of north in degrees) of the projector at (lat, lon), vs the WGS84 ellipsoid."""
    from lanelet2.core import GPSPoint

    d = 1e-4
    p0, pn = projector.forward(GPSPoint(lat, lon, 0.0)), projector.forward(GPSPoint(lat + d, lon, 0.0))
    s = math.sin(math.radians(lat))
    m = _WGS84_A * (1 - _WGS84_E2) / (1 - _WGS84_E2 * s * s) ** 1.5  # meridian radius of curvature
    true = m * math.radians(d)
    vx, vy = pn.x - p0.x, pn.y - p0.y
    return math.hypot(vx, vy) / true - 1.0, math.degrees(math.atan2(-vx, vy))


_NODE_TAG = re.compile(rb"<node\b[^>]*>")
_LATLON_ATTR = re.compile(rb"(\s(?:lat|lon)\s*=\s*)([\"'])[^\"']*\2")


def mirror_map(data: bytes, osm: OsmFile, origin: tuple[float, float], projector) -> bytes:
    """The OSM bytes of the map mirrored y -> -y in the projected frame of `origin`.

    For an origin on the equator (CARLA's (0, 0)) that is lat -> -lat (transverse Mercator is
    symmetric about the equator): a text substitution. Otherwise every node goes through the projector
    and back.
    """
    if origin[0] == 0.0:
        out, n = data, 0
        for q in (b'"', b"'"):
            a = b" lat=" + q
            k = out.count(a)
            if not k:
                continue
            n += k
            neg, plus = a + b"-" in out, a + b"+" in out
            out = out.replace(a, a + b"-")
            if neg:
                out = out.replace(a + b"--", a)
            if plus:
                out = out.replace(a + b"-+", a + b"-")
        if n == len(osm.node_ids):
            return out
        new_lat, new_lon = -osm.lat, osm.lon
    else:
        from lanelet2.core import BasicPoint3d, GPSPoint

        new_lat, new_lon = np.empty_like(osm.lat), np.empty_like(osm.lon)
        for i, (la, lo) in enumerate(zip(osm.lat.tolist(), osm.lon.tolist(), strict=True)):
            q = projector.forward(GPSPoint(la, lo, 0.0))
            g = projector.reverse(BasicPoint3d(q.x, -q.y, q.z))
            new_lat[i], new_lon[i] = g.lat, g.lon
    values = iter(zip(new_lat.tolist(), new_lon.tolist(), strict=True))
    count = [0]

    def node(m: re.Match) -> bytes:
        la, lo = next(values)
        count[0] += 1
        return _LATLON_ATTR.sub(
            lambda a: a[1] + a[2] + repr(la if a[1].strip().startswith(b"lat") else lo).encode() + a[2], m[0]
        )

    out = _NODE_TAG.sub(node, data)
    if count[0] != len(osm.node_ids):
        raise ValueError(f"mirroring a left-handed map: found {count[0]} <node> tags for {len(osm.node_ids)} nodes")
    return out


# ---------------------------------------------------------------------------- lanes
def _line_type(ls) -> str:
    attrs = ls.attributes
    t = attrs["type"] if "type" in attrs else ""
    s = attrs["subtype"] if "subtype" in attrs else ""
    return "_".join(x for x in (t, s) if x) or UNKNOWN_MARK


def _points(ls) -> np.ndarray:
    return np.array([(p.x, p.y) for p in ls], dtype=np.float64).reshape(-1, 2)


def inverted_lane_id(lanelet_id: int, all_positive: bool = True) -> int:
    """Lane id of a two-way lanelet driven against lanelet2's orientation of it.

    -id when every lanelet id of the map is positive (the usual case), else id + INVERTED_ID_OFFSET.
    """
    return -int(lanelet_id) if all_positive else int(lanelet_id) + INVERTED_ID_OFFSET


def _make_rules(path: Path, location: str, participant: str):
    import lanelet2

    try:
        return lanelet2.traffic_rules.create(location, participant)
    except RuntimeError as e:
        P = lanelet2.traffic_rules.Participants
        names = sorted(getattr(P, a) for a in dir(P) if not a.startswith("_"))
        raise ValueError(
            f"{path}: no lanelet2 traffic rules for location {location!r}, participant {participant!r} ({e}); "
            f"participants: {names}, locations: ['de']"
        ) from None


def read_lanelet2(
    path: str | Path,
    *,
    name: str | None = None,
    origin: tuple[float, float] | None = None,
    participant: str = "vehicle",
    location: str = "de",
    left_handed: bool | None = None,
) -> GlobalMap:
    """Read a Lanelet2 .osm map into a GlobalMap (see the module docstring for the semantics).

    Args:
        path: the .osm file.
        name: map name (default: the file stem).
        origin: (lat, lon) of the UTM projector origin; default metadata.json `lanelet_map_origin`
            (or `origin`), else (0, 0) with a warning.
        participant: lanelet2 traffic participant whose lanes and routing graph are read ('vehicle',
            'vehicle:car', 'vehicle:bus', 'bicycle', 'pedestrian', ...).
        location: lanelet2 traffic-rules location ('de', lanelet2's only one).
        left_handed: override metadata.json's `left_handed_coordinates` (the map is mirrored first).

    Raises:
        FileNotFoundError: no such file.
        ValueError: malformed XML, a reference to a missing element, bad lat/lon or origin, nodes the
            projector cannot map, unknown participant/location (messages name the file and element).
    """
    import lanelet2
    from lanelet2.io import Origin
    from lanelet2.projection import UtmProjector

    path = Path(path)  # step 1: parse and check the OSM file
    if not path.exists():
        raise FileNotFoundError(f"Lanelet2 map not found: {path}")
    name = name or path.stem
    meta = read_metadata(path)
    if left_handed is None:
        left_handed = bool(meta.get("left_handed_coordinates", False))
    data = path.read_bytes()
    osm = parse_osm(path, data)
    check_references(path, osm)
    lanelet_ids = sorted(r for r, (t, _) in osm.relations.items() if t.get("type") == "lanelet")
    if not lanelet_ids:
        raise ValueError(f"{path}: no lanelets in the map")
    origin = resolve_origin(path, origin, meta)  # step 2: origin and handedness
    projector = UtmProjector(Origin(*origin))
    check_origin(path, osm, origin, projector)
    rules = _make_rules(path, location, participant)

    lmap, skips = _load_map(path, data, osm, origin, projector, left_handed)
    graph = lanelet2.routing.RoutingGraph(lmap, rules)
    lanes = _lanes(path, lmap, graph, rules, osm, lanelet_ids, participant, skips)
    return GlobalMap.from_columns(name, "lanelet2", lanes, skips, str(path))


def _load_map(path: Path, data: bytes, osm: OsmFile, origin, projector, left_handed: bool):
    """(lanelet2 LaneletMap, skips) of the file (step 3), mirrored first when `left_handed`."""
    import lanelet2

    load_path, tmp = str(path), None
    if left_handed:
        fd, tmp = tempfile.mkstemp(suffix=".osm", prefix=f"{path.stem}_mirrored_")
        with os.fdopen(fd, "wb") as f:
            f.write(mirror_map(data, osm, origin, projector))
        load_path = tmp
    try:
        lmap, errors = lanelet2.io.loadRobust(load_path, projector)
    except Exception as e:  # lanelet2 raises its own exception types
        raise ValueError(f"{path}: lanelet2 could not parse the map ({e})") from e
    finally:
        if tmp is not None:
            os.unlink(tmp)
    skips: dict[str, int] = {}
    if errors:
        skips["lanelet2_parse_errors"] = len(errors)
        log.warning("%s: lanelet2 reported %d parse error(s), e.g. %s", path, len(errors), errors[0])
    return lmap, skips


def _way_points(lmap, osm: OsmFile):
    """`way_xy(way_id, inverted)`: (L, 2) lanelet2's projected points of a way's nodes (reversed if inverted)."""
    # lanelet2's projected points, indexed by node id; way node lists from the parse.
    pts = [(p.id, p.x, p.y) for p in lmap.pointLayer]
    pid = np.array([p[0] for p in pts], dtype=np.int64)
    order = np.argsort(pid)
    pid, pxy = pid[order], np.array([p[1:] for p in pts], dtype=np.float64).reshape(-1, 2)[order]
    way_index = {int(w): k for k, w in enumerate(osm.way_ids)}

    def way_xy(way_id: int, inverted: bool) -> np.ndarray:
        refs = osm.way_nodes(way_index[way_id])
        xy = pxy[np.searchsorted(pid, refs)]
        return xy[::-1].copy() if inverted else xy

    return way_xy


def _lanes(path: Path, lmap, graph, rules, osm: OsmFile, lanelet_ids: list[int], participant: str, skips) -> dict:
    """The lanes of the lanelets `participant` may use (step 4), as lists for `GlobalMap.build`; skips counted."""
    way_xy = _way_points(lmap, osm)
    all_positive = lanelet_ids[0] > 0
    centre_way = {
        r: next((ref for t, ref, role in osm.relations[r][1] if role == "centerline"), None) for r in lanelet_ids
    }

    def lane_id(ll) -> int:
        return inverted_lane_id(ll.id, all_positive) if ll.inverted() else int(ll.id)

    skip_reason = "not_passable_" + re.sub(r"\W", "_", participant)
    ids, centers, succ, lefts, rights, lmarks, rmarks, inter = [], [], [], [], [], [], [], []
    n_reversed = n_dup = 0
    skipped_subtypes: dict[str, int] = {}
    for llid in lanelet_ids:
        ll = lmap.laneletLayer.get(llid)
        views = [v for v in (ll, ll.invert()) if rules.canPass(v)]
        if not views:
            _count(skips, skip_reason)
            sub = _attr(ll, "subtype") or "?"
            skipped_subtypes[sub] = skipped_subtypes.get(sub, 0) + 1
            log.debug("%s: lanelet %d (subtype %r) skipped: %s", path, llid, sub, skip_reason)
            continue
        attrs = ll.attributes
        is_inter = "is_intersection" in attrs and attrs["is_intersection"] in ("yes", "true", "1")
        for v in views:
            lb, rb = v.leftBound, v.rightBound
            left, right = way_xy(lb.id, lb.inverted()), way_xy(rb.id, rb.inverted())
            cw = centre_way[llid]
            if cw is not None:
                c = way_xy(cw, v.inverted())
                if _runs_against(c, left, right):
                    c = c[::-1].copy()
                    n_reversed += 1
            else:
                c = _points(v.centerline)
            ids.append(lane_id(v))
            centers.append(c)
            fol = [lane_id(f) for f in graph.following(v, False)]
            uniq = list(dict.fromkeys(fol))  # lanelet2 lists some links twice (CARLA Town07)
            n_dup += len(fol) - len(uniq)
            succ.append(uniq)
            lefts.append(left)
            rights.append(right)
            lmarks.append(_line_type(lb))
            rmarks.append(_line_type(rb))
            inter.append(is_inter)
    _report_lanes(path, skips, n_reversed, n_dup, skip_reason, participant, skipped_subtypes)
    if not ids:
        raise ValueError(f"{path}: no lanelet of the map may be used by participant {participant!r}")
    return {"ids": ids, "centers": centers, "succ": succ, "lefts": lefts, "rights": rights,
            "lmarks": lmarks, "rmarks": rmarks, "inter": inter}  # fmt: skip


def _report_lanes(path, skips, n_reversed: int, n_dup: int, skip_reason: str, participant: str, subtypes) -> None:
    """Count and log what `_lanes` turned round, kept once or skipped."""
    if n_reversed:
        skips["reversed_centerlines"] = n_reversed
        log.warning("%s: %d stored centerline(s) ran against their lanelet's bounds; turned round", path, n_reversed)
    if n_dup:
        skips["duplicate_routing_links"] = n_dup
        log.info("%s: %d routing-graph link(s) listed twice by lanelet2; kept once", path, n_dup)
    if skip_reason in skips:
        log.info(
            "%s: %d lanelet(s) skipped, not for participant %r (%s)",
            path,
            skips[skip_reason],
            participant,
            ", ".join(f"{k} {v}" for k, v in sorted(subtypes.items())),
        )


def _attr(ll, key: str) -> str:
    return ll.attributes[key] if key in ll.attributes else ""


def _runs_against(c: np.ndarray, left: np.ndarray, right: np.ndarray) -> bool:
    """True when centerline c runs from the bounds' end to their start."""
    if len(c) < 2 or len(left) < 1 or len(right) < 1:
        return False
    (c0x, c0y), (c1x, c1y) = c[0].tolist(), c[-1].tolist()
    sx, sy = ((left[0] + right[0]) / 2).tolist()
    ex, ey = ((left[-1] + right[-1]) / 2).tolist()
    fwd = math.hypot(c0x - sx, c0y - sy) + math.hypot(c1x - ex, c1y - ey)
    rev = math.hypot(c0x - ex, c0y - ey) + math.hypot(c1x - sx, c1y - sy)
    return rev < fwd
