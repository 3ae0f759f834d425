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
) -> Path:
    """Write a Lanelet2 OSM file (real XML format: nodes in lat/lon via the UTM projector, ways, relations).

    Each lanelet dict has `id`, `left` (L, 2), `right` (L, 2) (metres, right-handed, along travel) and
    optionally `center`. Points equal to 1 mm share one node, so touching bounds connect. With
    `left_handed`, every y is negated and metadata.json says `left_handed_coordinates: true`.
    """
    from lanelet2.core import BasicPoint3d
    from lanelet2.io import Origin
    from lanelet2.projection import UtmProjector

    proj = UtmProjector(Origin(0.0, 0.0))
    nodes: dict[tuple[int, int], int] = {}
    node_xml, way_xml, rel_xml = [], [], []
    next_id = [100000]

    def nid(p) -> int:
        x, y = float(p[0]), float(p[1]) * (-1.0 if left_handed else 1.0)
        key = (round(x * 1000), round(y * 1000))
        if key not in nodes:
            nodes[key] = next_id[0]
            next_id[0] += 1
            gps = proj.reverse(BasicPoint3d(x, y, 0.0))
            node_xml.append(
                f'  <node id="{nodes[key]}" visible="true" version="1" '
                f'lat="{_xml_num(gps.lat)}" lon="{_xml_num(gps.lon)}">'
                f'<tag k="ele" v="0"/></node>'
            )
        return nodes[key]

    def way(points, tags) -> int:
        wid = next_id[0]
        next_id[0] += 1
        refs = [nid(p) for p in np.asarray(points, dtype=np.float64)]
        body = "".join(f'<nd ref="{r}"/>' for r in refs) + "".join(f'<tag k="{k}" v="{v}"/>' for k, v in tags.items())
        way_xml.append(f'  <way id="{wid}" visible="true" version="1">{body}</way>')
        return wid

    line_tags = {"type": "line_thin", "subtype": "solid"} if mark else {}
    for ll in lanelets:
        left = way(ll["left"], line_tags)
        right = way(ll["right"], {"type": "line_thin", "subtype": "dashed"} if mark else {})
        members = f'<member type="way" ref="{left}" role="left"/><member type="way" ref="{right}" role="right"/>'
        if centerline:
            c = ll.get("center")
            if c is None:
                c = (np.asarray(ll["left"], float) + np.asarray(ll["right"], float)) / 2
            members += f'<member type="way" ref="{way(c, {})}" role="centerline"/>'
        tags = '<tag k="type" v="lanelet"/><tag k="subtype" v="road"/><tag k="one_way" v="yes"/>'
        tags += f'<tag k="is_intersection" v="{"yes" if ll.get("intersection") else "no"}"/>'
        rel_xml.append(f'  <relation id="{ll["id"]}" visible="true" version="1">{members}{tags}</relation>')
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(
        '<?xml version="1.0"?>\n<osm version="0.6" generator="lanelet2">\n'
        + "\n".join(node_xml + way_xml + rel_xml)
        + "\n</osm>\n"
    )
    (path.parent / "metadata.json").write_text(json.dumps({"name": path.stem, "left_handed_coordinates": left_handed}))
    return path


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
