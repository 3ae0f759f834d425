"""Lanelet2 OSM files, step 1 of reading a map (lanelet2.py): parse the XML and check its references.

One expat pass reads what the reader needs (`OsmFile`: nodes with lat / lon, ways with their node refs,
relations with their tags and members), before lanelet2 sees the file. `check_references` then refuses a way
`nd` naming no node of the file, a lanelet without exactly one `left` and one `right` way member (or with more
than one `centerline`), and a relation member naming no element of the file: lanelet2 turns such references
into empty dummies and its RoutingGraph then crashes the process (segfault). Every error is a ValueError naming
the file, the lanelet / relation / way and the missing id.
"""

from __future__ import annotations

import math
import xml.parsers.expat
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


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
