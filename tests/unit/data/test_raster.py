import numpy as np
import pytest
from hypothesis import example, given, settings

from tests.graphs import inside_graph, seeds
from topogpt.data.scene.examples import example_graphs
from topogpt.data.scene.lane_graph import LaneGraph
from topogpt.data.scene.raster import Rasterizer, occupancy, rasterize, rasterize_batch
from topogpt.types import RasterCh

R = Rasterizer()


def _iou(a, b):
    return (a & b).sum() / max((a | b).sum(), 1)


def _near(a, b):
    """Share of a's pixels with a pixel of b within one pixel (8-neighbourhood)."""
    pad = np.pad(b, 1)
    grown = np.zeros_like(b)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            grown |= pad[1 + dr : 1 + dr + b.shape[0], 1 + dc : 1 + dc + b.shape[1]]
    return (a & grown).sum() / max(a.sum(), 1)


def test_shape_dtype_and_empty_scene():
    r = rasterize(LaneGraph.empty())
    assert r.shape == (2, 160, 256) and r.dtype == np.float32 and not r.any()
    assert rasterize_batch([]).shape == (0, 2, 160, 256)


def test_pixels_under_a_lane_carry_its_unit_direction_background_zero():
    lane = np.stack([np.linspace(-20, 20, 20), np.full(20, 0.2)], -1)
    diag = np.stack([np.linspace(30, 10, 20), np.linspace(-25, -5, 20)], -1)
    r = rasterize(LaneGraph(np.stack([lane, diag])))
    row = int((0.2 + 32) / 0.4)
    cols = np.arange(int((-20 + 52) / 0.40625) + 1, int((20 + 52) / 0.40625))
    assert np.allclose(r[RasterCh.DX, row, cols], 1.0) and np.allclose(r[RasterCh.DY, row, cols], 0.0)
    occ = occupancy(r)
    d = np.array([-1.0, 1.0]) / np.sqrt(2)
    on_diag = occ.copy()
    on_diag[row] = False
    assert np.allclose(r[RasterCh.DX][on_diag], d[0], atol=1e-6) and np.allclose(
        r[RasterCh.DY][on_diag], d[1], atol=1e-6
    )
    assert np.allclose(np.hypot(r[0], r[1])[occ], 1.0, atol=1e-6)
    assert (r[:, ~occ] == 0).all()
    # Every lane pixel lies on the lane: its centre within one pixel of the polyline.
    assert 85 <= occ[row].sum() <= 101


def _agree_with_opencv(g):
    ours, ref = R(g), Rasterizer(backend="opencv")(g)
    a, b = occupancy(ours), occupancy(ref)
    # The two line rasterisers set different numbers of pixels on diagonals: up to 3.7 % over seeds 0..399
    # and the hypothesis find 49260 (378 vs 364 pixels), while every pixel stays within one of the other's.
    assert abs(int(a.sum()) - int(b.sum())) <= 0.05 * b.sum() + 2
    assert _near(a, b) >= 0.99 and _near(b, a) >= 0.99


@settings(max_examples=25, deadline=None)
@given(seeds)
@example(49260)  # the widest pixel-count gap found so far (3.7 %)
def test_numpy_backend_agrees_with_opencv_within_a_pixel(seed):
    _agree_with_opencv(inside_graph(seed, n_chains=6))


@pytest.mark.parametrize("graph", example_graphs()[::4], ids=lambda g: g.name)
def test_examples_agree_with_opencv(graph):
    _agree_with_opencv(graph)


def test_batch_equals_single_and_is_deterministic():
    gs = example_graphs()[:5]
    b = rasterize_batch(gs)
    assert np.array_equal(b, np.stack([rasterize(g) for g in gs]))
    assert np.array_equal(b, rasterize_batch(gs))


@settings(max_examples=25, deadline=None)
@given(seeds)
def test_raster_of_mirrored_graph_is_the_mirrored_raster(seed):
    g = inside_graph(seed, n_chains=6)
    direct = R(g.mirror())
    flipped = R(g)[:, ::-1, :] * np.array([1.0, -1.0], np.float32)[:, None, None]
    assert _iou(occupancy(direct), occupancy(flipped)) >= 0.95
    both = occupancy(direct) & occupancy(flipped)
    assert np.mean(np.abs(direct[:, both] - flipped[:, both]).max(axis=0) < 1e-5) >= 0.95


@settings(max_examples=25, deadline=None)
@given(seeds)
def test_raster_of_rotated_graph_is_the_rotated_raster(seed):
    g = inside_graph(seed, n_chains=6)
    direct = occupancy(R(g.transform(np.pi)))  # 180 deg maps the grid onto itself
    turned = occupancy(R(g))[::-1, ::-1]
    assert _iou(direct, turned) >= 0.95


@settings(max_examples=25, deadline=None)
@given(seeds)
def test_raster_of_shifted_graph_is_the_shifted_raster(seed):
    g = inside_graph(seed, n_chains=6)
    dc, dr = 7, -4  # whole pixels
    res_x, res_y = R.bev.resolution
    moved = g.transform(0.0, (dc * res_x, dr * res_y)).crop(R.bev.x_range, R.bev.y_range)
    direct = occupancy(R(moved))
    shifted = np.zeros_like(direct)
    src = occupancy(R(g))
    shifted[max(dr, 0) : 160 + min(dr, 0), max(dc, 0) : 256 + min(dc, 0)] = src[
        max(-dr, 0) : 160 + min(-dr, 0), max(-dc, 0) : 256 + min(-dc, 0)
    ]
    assert _iou(direct, shifted) >= 0.95


@settings(max_examples=15, deadline=None)
@given(seeds)
def test_small_rotation_keeps_lanes_within_a_pixel(seed):
    import cv2

    g = inside_graph(seed, n_chains=6)
    theta = 0.2
    direct = occupancy(R(g.transform(theta).crop(R.bev.x_range, R.bev.y_range)))
    # Rotate the raster image about the ego origin (pixel (127.5, 79.5)); rows grow with y.
    res_x, res_y = R.bev.resolution
    c, s = np.cos(theta), np.sin(theta)
    scale = np.array([[1 / res_x, 0], [0, 1 / res_y]])
    lin = scale @ np.array([[c, -s], [s, c]]) @ np.linalg.inv(scale)
    centre = np.array([127.5, 79.5])
    m = np.hstack([lin, (centre - lin @ centre)[:, None]])
    img = occupancy(R(g)).astype(np.uint8) * 255
    warped = cv2.warpAffine(img, m, (256, 160), flags=cv2.INTER_NEAREST) > 0
    assert _near(direct, warped) >= 0.95 and _near(warped, direct) >= 0.95


def test_later_lanes_win_where_lanes_overlap():
    a = np.stack([np.linspace(-10, 10, 20), np.zeros(20)], -1)
    r = rasterize(LaneGraph(np.stack([a, a[::-1]])))
    row = int(32 / 0.4)
    assert (r[RasterCh.DX, row][occupancy(r)[row]] == -1.0).all()


def test_unknown_backend():
    with pytest.raises(ValueError, match="backend"):
        Rasterizer(backend="pillow")(LaneGraph.empty())
