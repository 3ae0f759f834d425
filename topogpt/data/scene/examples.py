"""Built-in example lane graphs: road layouts built from lane geometry rules, for reports, benchmarks and tests.

They are the map-independent stand-ins for when no map is at hand (the real maps come from
`topogpt.data.maps.sources`). Every layout follows the conventions a merged HD-map scene has: right-hand
traffic, 3.5 m lanes, connected lanes share their endpoint exactly, lanes split only at forks and
merges, K = 20 points per lane, cropped to the paper's BEV box.
"""

from __future__ import annotations

import numpy as np

from topogpt.data.scene.bev import PAPER_BEV
from topogpt.data.scene.geometry import evaluate_bezier
from topogpt.data.scene.lane_graph import LaneGraph

LANE_WIDTH = 3.5


def _unit(a: float) -> np.ndarray:
    return np.array([np.cos(a), np.sin(a)])


def _link(p0: np.ndarray, h0: float, p3: np.ndarray, h3: float, n: int = 64) -> np.ndarray:
    """Smooth connector from p0 (heading h0) to p3 (heading h3): a cubic Bezier with tangent handles."""
    d = np.linalg.norm(p3 - p0) / 3.0
    ctrl = np.stack([p0, p0 + d * _unit(h0), p3 - d * _unit(h3), p3])[None]
    return evaluate_bezier(ctrl, n)[0]


def _line(p0: np.ndarray, p1: np.ndarray, n: int = 32) -> np.ndarray:
    return p0 + np.linspace(0.0, 1.0, n)[:, None] * (p1 - p0)


class _Builder:
    """Collects polylines and edges; `graph()` resamples to k points and crops to the BEV range."""

    def __init__(self) -> None:
        self.lanes: list[np.ndarray] = []
        self.edges: list[tuple[int, int]] = []

    def add(self, poly: np.ndarray) -> int:
        self.lanes.append(np.asarray(poly, dtype=np.float64))
        return len(self.lanes) - 1

    def connect(self, a: int, b: int) -> None:
        # Snap: the successor starts exactly where the predecessor ends.
        self.lanes[b][0] = self.lanes[a][-1]
        self.edges.append((a, b))

    def graph(self, name: str, k: int = 20, theta: float = 0.0, shift: tuple[float, float] = (0.0, 0.0)) -> LaneGraph:
        g = LaneGraph.from_polylines(self.lanes, self.edges, k=k, name=name)
        return g.transform(theta, shift).crop(PAPER_BEV.x_range, PAPER_BEV.y_range, k=k)


def intersection(
    lanes_per_dir: int = 3, arm: float = 70.0, box: float = 14.0, name: str = "intersection", pose=(0.3, (6.0, -3.0))
) -> LaneGraph:
    """Four-way junction: `lanes_per_dir` in and out per arm, straight / left / right connectors."""
    b = _Builder()
    incoming: dict[tuple[int, int], int] = {}
    outgoing: dict[tuple[int, int], int] = {}
    for a in range(4):
        out = a * np.pi / 2  # heading of traffic leaving through arm a
        arm_dir = _unit(out)
        for i in range(lanes_per_dir):
            off = (i + 0.5) * LANE_WIDTH
            # Right-hand traffic: entering traffic keeps to its right, i.e. the left of the outward direction.
            left_of_out = _unit(out + np.pi / 2)
            p_in = arm_dir * arm + left_of_out * off
            incoming[a, i] = b.add(_line(p_in, arm_dir * box + left_of_out * off))
            right_of_out = -left_of_out
            outgoing[a, i] = b.add(_line(arm_dir * box + right_of_out * off, arm_dir * arm + right_of_out * off))
    for a in range(4):
        h_in = a * np.pi / 2 + np.pi
        for i in range(lanes_per_dir):
            src = incoming[a, i]
            targets = [((a + 2) % 4, i)]  # straight on
            if i == 0:
                targets.append(((a + 3) % 4, 0))  # left turn from the inner lane
            if i == lanes_per_dir - 1:
                targets.append(((a + 1) % 4, lanes_per_dir - 1))  # right turn from the outer lane
            for arm_out, j in targets:
                dst = outgoing[arm_out, j]
                p0, p3 = b.lanes[src][-1], b.lanes[dst][0]
                c = b.add(_link(p0, h_in, p3, arm_out * np.pi / 2))
                b.connect(src, c)
                b.connect(c, dst)
    return b.graph(name, theta=pose[0], shift=pose[1])


def highway(name: str = "highway_ramps", pose=(-0.1, (0.0, 2.0))) -> LaneGraph:
    """Three-lane curved carriageway with an exit ramp (fork) and an entry ramp (merge) on the right."""
    b = _Builder()
    xs = np.linspace(-75, 75, 151)

    def lane(y0: float, x0: float, x1: float) -> np.ndarray:
        x = xs[(xs >= x0) & (xs <= x1)]
        return np.stack([x, y0 + 6.0 * np.sin(x / 40.0)], axis=-1)

    for i in range(2):
        b.add(lane((i + 0.5) * LANE_WIDTH, -75, 75))
    r1, r2, r3 = (
        b.add(lane(-0.5 * LANE_WIDTH, -75, -10)),
        b.add(lane(-0.5 * LANE_WIDTH, -10, 25)),
        b.add(lane(-0.5 * LANE_WIDTH, 25, 75)),
    )
    b.connect(r1, r2)
    b.connect(r2, r3)
    p = b.lanes[r1][-1]
    h = np.arctan2(*(b.lanes[r1][-1] - b.lanes[r1][-2])[::-1])
    exit_ramp = b.add(_link(p, h, p + np.array([40.0, -22.0]), -0.4))
    b.connect(r1, exit_ramp)
    q = b.lanes[r3][0]
    h3 = np.arctan2(*(b.lanes[r3][1] - b.lanes[r3][0])[::-1])
    entry = b.add(_link(q - np.array([40.0, -20.0]), 0.45, q, h3))
    b.connect(entry, r3)
    # Oncoming carriageway (travel towards -x).
    for i in range(3):
        b.add(lane(-(i + 1.5) * LANE_WIDTH - 2.0, -75, 75)[::-1])
    return b.graph(name, theta=pose[0], shift=pose[1])


def two_way_curve(name: str = "two_way_curve", pose=(0.05, (0.0, 0.0))) -> LaneGraph:
    """Winding two-lane-per-direction road, a side street joining with a T junction."""
    b = _Builder()
    x = np.linspace(-80, 80, 161)
    centre = np.stack([x, 14.0 * np.sin(x / 25.0)], axis=-1)
    tang = np.gradient(centre, axis=0)
    normal = np.stack([-tang[:, 1], tang[:, 0]], axis=-1) / np.linalg.norm(tang, axis=-1, keepdims=True)
    split = 100  # index where the side street joins
    ids = {}
    for i, side in ((0, -1.0), (1, -1.0), (2, 1.0), (3, 1.0)):
        off = side * ((i % 2) + 0.5) * LANE_WIDTH
        poly = centre + normal * off
        if side < 0:  # forward lanes, split at the junction
            ids[i] = (b.add(poly[: split + 1]), b.add(poly[split:]))
            b.connect(*ids[i])
        else:  # backward lanes
            ids[i] = (b.add(poly[::-1][: len(x) - split]), b.add(poly[::-1][len(x) - split - 1 :]))
            b.connect(*ids[i])
    # Side street from the right (negative normal side) into the outer forward lane: a merge.
    j = ids[1][0]
    p = b.lanes[j][-1]
    h = np.arctan2(*(b.lanes[j][-1] - b.lanes[j][-2])[::-1])
    side = b.add(_link(p - normal[split] * 30 - tang[split] * 5, h - np.pi / 2 + 0.2, p, h))
    b.connect(side, ids[1][1])
    return b.graph(name, theta=pose[0], shift=pose[1])


def example_graphs() -> list[LaneGraph]:
    """The built-in example scenes: four layouts, each seen from four ego poses (16 scenes)."""
    makers = {
        "intersection": lambda name, pose: intersection(name=name, pose=pose),
        "intersection_2x2": lambda name, pose: intersection(lanes_per_dir=2, name=name, pose=pose),
        "highway_ramps": lambda name, pose: highway(name=name, pose=pose),
        "two_way_curve": lambda name, pose: two_way_curve(name=name, pose=pose),
    }
    poses = ((0.3, (6.0, -3.0)), (0.4, (8.0, 3.0)), (-0.7, (-10.0, -5.0)), (np.pi, (0.0, 0.0)))
    return [make(f"{key}@pose{j}", pose) for key, make in makers.items() for j, pose in enumerate(poses)]
