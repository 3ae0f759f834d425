"""Writers of small map fixtures in their real formats (used by the reader tests)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def _xml_num(v: float) -> str:
    return f"{v:.11f}"


def write_lanelet2_osm(
    path: Path,
    lanelets: list[dict],
    *,
    left_handed: bool = False,
    centerline: bool = True,
    mark: str | None = "line_thin",
    origin: tuple[float, float] = (0.0, 0.0),
    metadata: dict | bool | None = None,
    share_ways: bool = False,
) -> Path:
    """Write a Lanelet2 OSM file (real XML format: nodes in lat/lon via the UTM projector, ways, relations).

    Each lanelet dict has `id`, `left` (L, 2), `right` (L, 2) (metres, right-handed, along travel) and
    optionally `center`. Points equal to 1 mm share one node, so touching bounds connect. With
    `left_handed`, every y is negated and metadata.json says `left_handed_coordinates: true`.

    Real-map features: `origin` (lat, lon) of the projector the nodes are written with; `metadata`
    extra metadata.json fields (e.g. `lanelet_map_origin`; `None` values drop a field, and
    `metadata=False` writes no metadata.json); `share_ways`: a bound whose nodes equal an already
    written way's (in either order) reuses that way, stored in the first writer's order, as real maps
    share one way between neighbouring lanelets. Per lanelet: `subtype` (default 'road'), `one_way`
    ('yes' by default; None writes no tag), `reverse` (roles among 'left', 'right', 'center' whose
    way is stored against the travel direction), `tags` (extra lanelet tags).
    """
    w = _OsmWriter(origin, left_handed)
    rel_xml = [_lanelet_relation(w, ll, mark=mark, centerline=centerline, share_ways=share_ways) for ll in lanelets]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(
        '<?xml version="1.0"?>\n<osm version="0.6" generator="lanelet2">\n'
        + "\n".join(w.node_xml + w.way_xml + rel_xml)
        + "\n</osm>\n"
    )
    if metadata is not False:
        meta = {"name": path.stem, "left_handed_coordinates": left_handed, **(metadata or {})}
        (path.parent / "metadata.json").write_text(json.dumps({k: v for k, v in meta.items() if v is not None}))
    return path


class _OsmWriter:
    """The nodes and ways of an OSM file being written: points equal to 1 mm share a node."""

    def __init__(self, origin: tuple[float, float], left_handed: bool) -> None:
        from lanelet2.io import Origin
        from lanelet2.projection import UtmProjector

        self.proj = UtmProjector(Origin(*origin))
        self.left_handed = left_handed
        self.nodes: dict[tuple[int, int], int] = {}
        self.written: dict[tuple[int, ...], int] = {}  # node ids of a shared-able way (both orders) -> way id
        self.node_xml: list[str] = []
        self.way_xml: list[str] = []
        self.next_id = 100000

    def nid(self, p) -> int:
        from lanelet2.core import BasicPoint3d

        x, y = float(p[0]), float(p[1]) * (-1.0 if self.left_handed else 1.0)
        key = (round(x * 1000), round(y * 1000))
        if key not in self.nodes:
            self.nodes[key] = self.next_id
            self.next_id += 1
            gps = self.proj.reverse(BasicPoint3d(x, y, 0.0))
            self.node_xml.append(
                f'  <node id="{self.nodes[key]}" visible="true" version="1" '
                f'lat="{_xml_num(gps.lat)}" lon="{_xml_num(gps.lon)}">'
                f'<tag k="ele" v="0"/></node>'
            )
        return self.nodes[key]

    def way(self, points, tags, reverse: bool = False, share: bool = False) -> int:
        refs = [self.nid(p) for p in np.asarray(points, dtype=np.float64)]
        if reverse:
            refs = refs[::-1]
        if share and tuple(refs) in self.written:
            return self.written[tuple(refs)]
        wid = self.next_id
        self.next_id += 1
        if share:
            self.written[tuple(refs)] = self.written[tuple(refs[::-1])] = wid
        body = "".join(f'<nd ref="{r}"/>' for r in refs) + "".join(f'<tag k="{k}" v="{v}"/>' for k, v in tags.items())
        self.way_xml.append(f'  <way id="{wid}" visible="true" version="1">{body}</way>')
        return wid


def _lanelet_relation(w: _OsmWriter, ll: dict, *, mark: str | None, centerline: bool, share_ways: bool) -> str:
    """The `<relation>` of one lanelet dict (`write_lanelet2_osm`), its ways written into `w`."""
    line_tags = {"type": "line_thin", "subtype": "solid"} if mark else {}
    rev = set(ll.get("reverse", ()))
    left = w.way(ll["left"], line_tags, "left" in rev, share_ways)
    right = w.way(ll["right"], {"type": "line_thin", "subtype": "dashed"} if mark else {}, "right" in rev, share_ways)
    members = f'<member type="way" ref="{left}" role="left"/><member type="way" ref="{right}" role="right"/>'
    if centerline:
        c = ll.get("center")
        if c is None:
            c = (np.asarray(ll["left"], float) + np.asarray(ll["right"], float)) / 2
        members += f'<member type="way" ref="{w.way(c, {}, "center" in rev)}" role="centerline"/>'
    tags = f'<tag k="type" v="lanelet"/><tag k="subtype" v="{ll.get("subtype", "road")}"/>'
    if ll.get("one_way", "yes") is not None:
        tags += f'<tag k="one_way" v="{ll.get("one_way", "yes")}"/>'
    tags += f'<tag k="is_intersection" v="{"yes" if ll.get("intersection") else "no"}"/>'
    tags += "".join(f'<tag k="{k}" v="{v}"/>' for k, v in ll.get("tags", {}).items())
    return f'  <relation id="{ll["id"]}" visible="true" version="1">{members}{tags}</relation>'


#: Georeferenced origin of `ordinary_map` (near Karlsruhe, as the Lanelet2 project's sample map).
ORDINARY_ORIGIN = (49.0, 8.4)


def ordinary_map() -> list[dict]:
    """A right-handed Lanelet2 map with the features of real (Autoware / Lanelet2 project) maps.

    Write it with `share_ways=True`. A two-lane road along x with lanes in both directions:
    10 (x 0 -> 20, eastbound) -> {12 (x 20 -> 40), 13 (curving south)}; 14 (x 40 -> 20, westbound)
    -> 11 (x 20 -> 0). The middle line y = 0 is the left bound of 10 and 11 (stored in 10's order,
    against 11) and of 12 and 14 (14 is written first: stored against 12); 12's right bound is stored
    reversed. Two-way lanelets (`one_way=no`) 21 (x -40 -> -20) -> 20 (x -20 -> 0) -> 10 (their inverses
    -20 -> -21). Not for vehicles: bicycle lane 41 beside 10 (sharing 10's right bound), crosswalk 40
    across x = 4..6, walkway 42 north of 11.
    Vehicle routing links: 10->12, 10->13, 14->11, 21->20, 20->10, inv20->inv21.
    """
    lls = []

    def lane(lid, x0, x1, y_left, y_right, n=5, **kw):
        x = np.linspace(x0, x1, n)
        return {
            "id": lid,
            "left": np.stack([x, np.full(n, y_left)], 1),
            "right": np.stack([x, np.full(n, y_right)], 1),
            **kw,
        }

    lls.append(lane(10, 0, 20, 0.0, -3.5))
    lls.append(lane(11, 20, 0, 0.0, 3.5))
    lls.append(lane(14, 40, 20, 0.0, 3.5))
    lls.append(lane(12, 20, 40, 0.0, -3.5, reverse=("right",)))
    lls.append(
        {
            "id": 13,
            "left": np.array([[20, 0], [25, -2], [28, -6], [30, -12]], float),
            "right": np.array([[20, -3.5], [23, -4.6], [25, -7.5], [26.5, -12]], float),
        }
    )
    lls.append(lane(20, -20, 0, 0.0, -3.5, one_way="no"))
    lls.append(lane(21, -40, -20, 0.0, -3.5, one_way="no"))
    lls.append(lane(41, 0, 20, -3.5, -5.0, subtype="bicycle_lane"))
    lls.append(lane(42, 20, 0, 3.5, 5.5, subtype="walkway", one_way=None))
    y = np.linspace(-3.5, 3.5, 3)
    lls.append(
        {
            "id": 40,
            "left": np.stack([np.full(3, 4.0), y], 1),
            "right": np.stack([np.full(3, 6.0), y], 1),
            "subtype": "crosswalk",
            "one_way": None,
        }
    )
    return lls


def straight(x0: float, x1: float, y: float, n: int = 5, width: float = 3.5) -> dict:
    """Left / right bounds of a straight lane along +x from x0 to x1 centred on y."""
    x = np.linspace(x0, x1, n)
    return {"left": np.stack([x, np.full(n, y + width / 2)], 1), "right": np.stack([x, np.full(n, y - width / 2)], 1)}


def chain_map() -> list[dict]:
    """A -> B -> {C, D}: two merged-able lanes, then a fork (C straight on, D shifted)."""
    a = {"id": 1, **straight(0, 10, 0)}
    b = {"id": 2, **straight(10, 20, 0)}
    c = {"id": 3, **straight(20, 30, 0)}
    d_left = np.array([[20, 1.75], [25, 3.0], [30, 5.25]])
    d_right = np.array([[20, -1.75], [25, -0.5], [30, 1.75]])
    d = {"id": 4, "left": d_left, "right": d_right}
    return [a, b, c, d]
