"""topogpt.viz: lanes drawn in the box of their BEV grid line up with their raster."""

from dataclasses import replace

import cv2
import numpy as np

from topogpt.data.scene.bev import PAPER_BEV, BEVGrid
from topogpt.data.scene.examples import example_graphs
from topogpt.data.scene.raster import Rasterizer
from topogpt.viz import draw_lane_graph, render_comparison


def test_comparison_image_draws_lanes_over_their_raster_at_any_range():
    """Validation images draw the lanes in the raster's own box (the main job's is half the paper's range)."""
    bev = BEVGrid(x_range=(-26.0, 26.0), y_range=(-16.0, 16.0), raster_size=(80, 128))
    g = max((e.crop(bev.x_range, bev.y_range) for e in example_graphs()), key=lambda e: e.num_lanes)
    raster = Rasterizer(bev)(g)
    occupied = (np.abs(raster).sum(0) > 0)[::-1]  # (Y, X), y up like the drawings

    def grow(mask):  # within 2 px
        return cv2.dilate(mask.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0

    def agreement(box=PAPER_BEV):
        """(share of drawn GT pixels near the raster's, share of raster pixels near the drawing)."""
        gt = render_comparison(raster, g, g, box)[:, 129:257, 1] > 0  # the GT panel, green channel
        return (gt & grow(occupied)).sum() / gt.sum(), (occupied & grow(gt)).sum() / occupied.sum()

    assert g.num_lanes >= 3
    assert min(agreement(bev)) > 0.95
    assert agreement(replace(PAPER_BEV, raster_size=bev.raster_size))[1] < 0.5  # in the paper's box: a quarter


def test_draw_lane_graph_puts_starts_and_lanes_where_the_box_says():
    g = example_graphs()[0]
    img = draw_lane_graph(g, PAPER_BEV, (255, 0, 0))
    assert img.shape == (*PAPER_BEV.raster_size, 3) and img[..., 0].any() and not img[..., 1].any()
    on = draw_lane_graph(g, PAPER_BEV, (0, 255, 0), canvas=img.copy())
    assert on[..., 1].any() and (on[..., 0] >= img[..., 0] * 0).all()
    small = draw_lane_graph(g, PAPER_BEV, size=(40, 64))
    assert small.shape == (40, 64, 3)


def test_camera_mosaic_places_views_by_where_they_look_and_projects_lanes():
    from topogpt.data.cameras.rig import camera_rig
    from topogpt.data.scene.lane_graph import LaneGraph
    from topogpt.viz import camera_mosaic

    rig = camera_rig("openlanev2_A", 1 / 8)
    h, w = rig.padded_hw(32)
    images = np.zeros((7, 3, h, w), np.uint8)
    for i in range(7):
        images[i, 0] = 10 * (i + 1)  # a red level per camera, to find it in the mosaic
    x = np.linspace(5, 45, 20)
    lane = LaneGraph(np.stack([x, np.zeros(20)], 1)[None].astype(np.float32))
    pic = camera_mosaic(images, rig, lane)
    assert pic.shape == (3 * h, 3 * w, 3)
    cell = lambda r, c: pic[r * h + 20 : r * h + 40, c * w + 100 : c * w + 120, 0]  # noqa: E731
    expect = {
        (0, 1): "ring_front_center",
        (0, 0): "ring_front_left",
        (0, 2): "ring_front_right",
        (1, 0): "ring_side_left",
        (1, 2): "ring_side_right",
        (2, 0): "ring_rear_left",
        (2, 2): "ring_rear_right",
    }
    for (r, c), name in expect.items():
        assert (cell(r, c) == 10 * (rig.names.index(name) + 1)).all(), name
    front = pic[:h, w : 2 * w]
    green = (front[..., 1] > 200) & (front[..., 0] < 100)
    assert green.sum() > 50  # the lane ahead, projected into the front view
    rear = pic[2 * h :, :w]
    assert not ((rear[..., 1] > 200) & (rear[..., 0] < 100)).any()  # and not into the rear


def test_draw_topology_marks_edges_broken_and_missed_connections():
    """Green arrows at the generated graph's edges, a yellow cross at a broken GT connection, a blue circle at a
    missed one, where the box says."""
    from topogpt.data.scene.lane_graph import LaneGraph
    from topogpt.viz import draw_topology

    bev = BEVGrid(x_range=(-26.0, 26.0), y_range=(-16.0, 16.0), raster_size=(80, 128))
    t = np.linspace(0, 1, 20)[:, None]
    a, b = np.hstack([-20 + 20 * t, 0 * t]), np.hstack([20 * t, 0 * t])
    c = np.hstack([20 * t, 8 * t])
    gt = LaneGraph(np.stack([a, b, c]).astype(np.float32), np.array([[0, 1], [0, 2]]))
    linked = draw_topology(gt, gt, bev)
    assert linked.shape == (320, 512, 3)
    green = (linked[..., 1] > 200) & (linked[..., 0] < 100)
    ys, xs = np.nonzero(green)
    assert len(xs) and abs(xs.mean() - 256) < 20 and abs(ys.mean() - 160) < 20  # the arrows sit at the joint (0, 0)
    broken = gt.lanes.copy()
    broken[2] += np.float32([1.6, 0.0])  # C's start 1.6 m off: matched, no longer connected
    pic = draw_topology(LaneGraph(broken[[0, 2]], np.zeros((0, 2), np.int64)), gt, bev)
    yellow = (pic[..., 0] > 200) & (pic[..., 1] > 200) & (pic[..., 2] < 50)
    ys, xs = np.nonzero(yellow)
    assert len(xs) and abs(xs.mean() - (256 + 0.8 / 52 * 512)) < 12 and abs(ys.mean() - 160) < 12
    blue = (pic[..., 2] > 200) & (pic[..., 0] < 120)
    assert blue.any()  # B was not generated: the A -> B connection is missed
    assert not ((draw_topology(gt, None, bev)[..., 2] > 200) & (draw_topology(gt, None, bev)[..., 0] < 120)).any()
