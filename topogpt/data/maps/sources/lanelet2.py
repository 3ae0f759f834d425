"""Lanelet2 OSM reader: lanes, directions and successors as lanelet2 itself defines them.

Reading a map takes four steps:

1. **Parse and check the OSM XML** (one expat pass, before lanelet2 sees the file): every node has a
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
import xml.parsers.expat
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from topogpt.data.maps.sources.base import UNKNOWN_MARK, GlobalMap, _count

log = logging.getLogger(__name__)

#: Nodes farther than this from the projection origin get a warning (metres).
FAR_FROM_ORIGIN_M = 50_000.0
#: Inverted-lanelet lane ids when the map has lanelet ids <= 0 (then -id could collide).
INVERTED_ID_OFFSET = 1 << 62
_WGS84_A = 6378137.0
_WGS84_E2 = 6.69437999014e-3


# ---------------------------------------------------------------------------- OSM parse + checks
@dataclass
class OsmFile:
    """What the reader needs of an OSM file: nodes, ways (their node refs), relations."""

    node_ids: np.ndarray  # (P,) int64, file order
    lat: np.ndarray  # (P,) float64
    lon: np.ndarray  # (P,) float64
    way_ids: np.ndarray  # (W,) int64
    way_refs: np.ndarray  # (sum, ) int64 node ids of all ways, concatenated
    way_offsets: np.ndarray  # (W + 1,) int64
    relations: dict[int, tuple[dict[str, str], list[tuple[str, int, str]]]] = field(default_factory=dict)

    def way_nodes(self, k: int) -> np.ndarray:
        return self.way_refs[self.way_offsets[k] : self.way_offsets[k + 1]]


def _int(path: Path, what: str, v: str | None) -> int:
    try:
        return int(v)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ValueError(f"{path}: {what}: not an integer id ({v!r})") from None


def parse_osm(path: Path, data: bytes) -> OsmFile:
    """Parse OSM XML bytes (one expat pass). Raises ValueError on malformed XML or ids."""
    nid: list[str] = []
    nlat: list[str | None] = []
    nlon: list[str | None] = []
    wids: list[str] = []
    refs: list[str] = []
    offs: list[int] = []
    rels: dict[int, tuple[dict[str, str], list[tuple[str, int, str]]]] = {}
    rel: list = [None]  # (tags, members) of the relation being read; None inside a node or way

    # Children come right after their parent's start tag, so the last node / way / relation started
    # owns a `tag`, `nd` or `member`: no end handler needed. Branches ordered by frequency.
    def start(name, attrs):
        if name == "node":
            nid.append(attrs.get("id"))
            nlat.append(attrs.get("lat"))
            nlon.append(attrs.get("lon"))
            rel[0] = None
        elif name == "tag":
            if rel[0] is not None:
                rel[0][0][attrs.get("k", "")] = attrs.get("v", "")
        elif name == "nd":
            refs.append(attrs.get("ref"))
        elif name == "way":
            wids.append(attrs.get("id"))
            offs.append(len(refs))
            rel[0] = None
        elif name == "relation":
            rid = _int(path, "relation", attrs.get("id"))
            rel[0] = rels[rid] = ({}, [])
            rel_ids.append(rid)
        elif name == "member" and rel[0] is not None:
            role = attrs.get("role", "")
            ref = _int(path, f"relation {rel_ids[-1]}: member {role!r}", attrs.get("ref"))
            rel[0][1].append((attrs.get("type", ""), ref, role))

    rel_ids: list[int] = []
    p = xml.parsers.expat.ParserCreate()
    p.StartElementHandler = start
    try:
        p.Parse(data, True)
    except xml.parsers.expat.ExpatError as e:
        raise ValueError(f"{path}: not valid OSM XML ({e})") from e

    def ints(vals: list, what: str) -> np.ndarray:
        try:
            return np.array(vals, dtype=np.int64)
        except (TypeError, ValueError):
            bad = next(i for i, v in enumerate(vals) if not _is_int(v))
            raise ValueError(f"{path}: {what} #{bad + 1}: not an integer id ({vals[bad]!r})") from None

    node_ids = ints(nid, "node")
    lat = _floats(path, node_ids, nlat, "lat", 90.0)
    lon = _floats(path, node_ids, nlon, "lon", 180.0)
    way_ids = ints(wids, "way")
    offs.append(len(refs))
    try:
        way_refs = np.array(refs, dtype=np.int64)
    except (TypeError, ValueError):
        bad = next(i for i, v in enumerate(refs) if not _is_int(v))
        k = int(np.searchsorted(np.array(offs), bad, side="right")) - 1
        raise ValueError(f"{path}: way {wids[k]}: nd ref {refs[bad]!r} is not an integer id") from None
    return OsmFile(node_ids, lat, lon, way_ids, way_refs, np.array(offs, dtype=np.int64), rels)


def _is_int(v) -> bool:
    try:
        int(v)
    except (TypeError, ValueError):
        return False
    return True


def _floats(path: Path, ids: np.ndarray, vals: list, name: str, limit: float) -> np.ndarray:
    try:
        out = np.array(vals, dtype=np.float64)
    except (TypeError, ValueError):
        out = None
    if out is None or not (np.isfinite(out).all() and (np.abs(out) <= limit).all()):
        for i, v in enumerate(vals):
            try:
                f = float(v)
            except (TypeError, ValueError):
                raise ValueError(f"{path}: node {ids[i]}: field {name!r} is not a number ({v!r})") from None
            if not (math.isfinite(f) and abs(f) <= limit):
                raise ValueError(f"{path}: node {ids[i]}: field {name!r} = {v} is outside [-{limit:g}, {limit:g}]")
    return out  # type: ignore[return-value]


def check_references(path: Path, osm: OsmFile) -> None:
    """Raise ValueError when a way or relation refers to an element the file does not have.

    Lanelets must have exactly one left and one right way member and at most one centerline.
    """
    nodes = np.sort(osm.node_ids)
    ways = set(osm.way_ids.tolist())
    users: dict[int, int] = {}  # way id -> a lanelet using it (for the messages)
    for rid, (tags, members) in osm.relations.items():
        if tags.get("type") == "lanelet":
            for t, ref, role in members:
                if t == "way" and role in ("left", "right", "centerline"):
                    users.setdefault(ref, rid)
    if len(osm.way_refs):
        pos = np.searchsorted(nodes, osm.way_refs).clip(0, max(len(nodes) - 1, 0))
        missing = nodes[pos] != osm.way_refs if len(nodes) else np.ones(len(osm.way_refs), bool)
        if missing.any():
            i = int(np.flatnonzero(missing)[0])
            k = int(np.searchsorted(osm.way_offsets, i, side="right")) - 1
            w = int(osm.way_ids[k])
            by = f" (a bound of lanelet {users[w]})" if w in users else ""
            raise ValueError(f"{path}: way {w}{by} points at missing node {int(osm.way_refs[i])}")
    node_set = None
    for rid, (tags, members) in osm.relations.items():
        is_ll = tags.get("type") == "lanelet"
        what = f"lanelet {rid}" if is_ll else f"relation {rid} (type {tags.get('type', '?')!r})"
        if is_ll:
            for role, most in (("left", 1), ("right", 1), ("centerline", 1)):
                got = [m for m in members if m[2] == role]
                if len(got) > most or (role != "centerline" and not got):
                    raise ValueError(f"{path}: {what} has {len(got)} '{role}' members, expected exactly one")
                if got and got[0][0] != "way":
                    raise ValueError(f"{path}: {what}: '{role}' member {got[0][1]} is a {got[0][0]}, not a way")
        for t, ref, role in members:
            if t == "way":
                ok = ref in ways
            elif t == "relation":
                ok = ref in osm.relations
            elif t == "node":
                if node_set is None:
                    node_set = set(osm.node_ids.tolist())
                ok = ref in node_set
            else:
                raise ValueError(f"{path}: {what}: member {ref} (role {role!r}) has unknown type {t!r}")
            if not ok:
                raise ValueError(f"{path}: {what}: member '{role}' points at missing {t} {ref}")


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

    path = Path(path)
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
    origin = resolve_origin(path, origin, meta)
    projector = UtmProjector(Origin(*origin))
    check_origin(path, osm, origin, projector)
    rules = _make_rules(path, location, participant)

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
    graph = lanelet2.routing.RoutingGraph(lmap, rules)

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
            ", ".join(f"{k} {v}" for k, v in sorted(skipped_subtypes.items())),
        )
    if not ids:
        raise ValueError(f"{path}: no lanelet of the map may be used by participant {participant!r}")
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
