"""Rendering camera images from lane-graph scenes: markings land where the rig projects them, the mark
inference (edges solid, same-direction neighbours dashed, opposite ones a centre line, junctions bare),
stop lines, vehicles, the sky, determinism, and real CARLA scenes."""

from __future__ import annotations

import numpy as np
import pytest

from topogpt.data.cameras.render import (
    CENTRE,
    DASHED,
    NONE,
    SOLID,
    RenderConfig,
    RoadScene,
    draw_texture,
    ground_homography,
    horizon,
    infer_marks,
    place_vehicles,
    render_frame,
    resample_flat,
    stop_lines,
    tangents_flat,
    to_texels,
    vehicle_views,
)
from topogpt.data.cameras.rig import camera_rig

A = camera_rig("openlanev2_A", scale=1 / 8)
B = camera_rig("openlanev2_B", scale=1 / 8)
PLAIN = RenderConfig(vehicles=(0, 0), brightness=0.0, exposure=0.0, white_balance=0.0, noise=0.0)


def straight(y: float, x0: float = -40.0, x1: float = 40.0, k: int = 20) -> np.ndarray:
    x = np.linspace(x0, x1, k)
    return np.stack([x, np.full(k, y)], axis=1)


def spot_scene(points: np.ndarray) -> RoadScene:
    """A bare scene whose only markings are 1 m x 1 m patches (five parallel 1 m solid strokes) centred
    on `points`."""
    bounds = [
        (np.array([[x - 0.5, y + dy], [x + 0.5, y + dy]]), "left", -1, "solid")
        for x, y in points
        for dy in (-0.4, -0.2, 0.0, 0.2, 0.4)
    ]
    return RoadScene(np.zeros((0, 2, 2)), np.zeros((0, 2), np.int64), bounds=bounds)


@pytest.mark.parametrize("rig", [A, B, A.jittered(1), B.jittered(2)], ids=["A", "B", "A-jitter", "B-jitter"])
def test_a_marking_lands_on_its_projected_pixel(rig):
    rng = np.random.default_rng(0)
    # patches all round the ego, one at a time (so each view sees one blob), 6 to 16 m away
    ang, dist = rng.uniform(-np.pi, np.pi, 16), rng.uniform(6, 16, 16)
    pts = np.stack([1.3 + dist * np.cos(ang), dist * np.sin(ang)], axis=1)
    bare = render_frame(spot_scene(np.zeros((0, 2))), rig, PLAIN, seed=3).astype(np.float64)
    bare_tex = draw_texture(spot_scene(np.zeros((0, 2))), PLAIN, np.random.default_rng(3)).astype(np.float64)
    hom = ground_homography(rig, PLAIN)
    checked = 0
    for p in pts:
        # in the texture, the paint is centred on the patch (sub-texel)
        tex_paint = draw_texture(spot_scene(p[None]), PLAIN, np.random.default_rng(3)) - bare_tex
        rows, cols = np.nonzero(tex_paint > 0)
        wt = tex_paint[rows, cols]
        centre = np.array([(cols * wt).sum(), (rows * wt).sum()]) / wt.sum()
        assert np.hypot(*(centre - to_texels(p, PLAIN))) < 0.25  # 3 cm
        # in every camera that sees the patch whole, its blob is centred where the projection of the
        # painted texels puts it (each texel weighted by its paint and its projected area)
        imgs = render_frame(spot_scene(p[None]), rig, PLAIN, seed=3).astype(np.float64)
        paint = (imgs - bare).mean(axis=3)  # the patch only: same seed, same ground and sky
        corners = np.array([[p[0] + dx, p[1] + dy, rig.ground_z] for dx in (-0.7, 0.7) for dy in (-0.7, 0.7)])
        cpx, cdepth, _ = rig.project(corners)
        for cam in range(rig.num_cameras):
            h, w = rig.hw[cam]
            c = cpx[cam]
            seen = (
                (cdepth[cam] > rig.near).all()
                and (c >= 2).all()
                and (c[:, 0] < w - 2).all()
                and (c[:, 1] < h - 2).all()
            )
            if not seen:
                assert (cdepth[cam] > 0).any() or (np.abs(paint[cam]) < 1e-9).all()  # behind: no paint
                continue
            hm = hom[cam]
            uvw = np.stack([cols, rows, np.ones_like(cols)], axis=1) @ hm.T
            uv = uvw[:, :2] / uvw[:, 2:]
            jac = np.stack(
                [
                    (hm[0, :2][None] - uv[:, :1] * hm[2, :2][None]) / uvw[:, 2:],
                    (hm[1, :2][None] - uv[:, 1:] * hm[2, :2][None]) / uvw[:, 2:],
                ],
                axis=1,
            )
            texel_area = np.abs(np.linalg.det(jac))
            if texel_area.mean() < 0.25:
                continue  # texels under half a pixel: the warp's point sampling aliases them (docs)
            area = texel_area * wt
            want = (uv * area[:, None]).sum(0) / area.sum()
            r2, c2 = np.nonzero(paint[cam] > 1)
            assert len(r2), f"camera {rig.names[cam]}: no marking near {want}"
            w2 = paint[cam][r2, c2]
            got = np.array([(c2 * w2).sum(), (r2 * w2).sum()]) / w2.sum()
            assert np.hypot(*(got - want)) < 1.0, (rig.names[cam], got, want)
            # and that is within a pixel of the patch centre's projection, bar the perspective bias
            px, _, _ = rig.project(np.array([[p[0], p[1], rig.ground_z]]))
            assert np.hypot(*(got - px[cam, 0])) < 2.0
            checked += 1
    assert checked >= 8


def test_texture_and_homography_conventions():
    cfg = RenderConfig()
    # texel (col, row) centres at x0 + (col + 0.5) res, y0 + (row + 0.5) res
    np.testing.assert_allclose(
        to_texels(np.array([cfg.x_range[0] + 0.5 * cfg.res, cfg.y_range[0] + 0.5 * cfg.res]), cfg), [0.0, 0.0]
    )
    rng = np.random.default_rng(1)
    g = np.stack([rng.uniform(-50, 50, 50), rng.uniform(-30, 30, 50)], axis=1)
    tex = np.concatenate([to_texels(g, cfg), np.ones((50, 1))], axis=1)
    hom = ground_homography(A, cfg)
    uvw = np.einsum("sij,nj->sni", hom, tex)
    px, _, visible = A.project(np.concatenate([g, np.full((50, 1), A.ground_z)], axis=1))
    got = uvw[..., :2] / uvw[..., 2:]
    np.testing.assert_allclose(got[visible], px[visible], atol=1e-6)
    # the horizon line: road pixels below it, sky above
    line = horizon(A)
    assert (np.einsum("si,sni->sn", line[:, :2], np.nan_to_num(px)) + line[:, 2:] < 0)[visible].all()


def lanes_scene(lanes, edges=(), is_intersection=None) -> RoadScene:
    lanes = np.stack(lanes).astype(np.float64)
    return RoadScene(lanes, np.asarray(edges, np.int64).reshape(-1, 2), is_intersection=is_intersection)


def side_classes(marks, scene, lane: int, side: int, xmax: float = 30.0) -> np.ndarray:
    """Mark classes of one lane's left (+1) or right (-1) inferred boundary samples with |x| < xmax."""
    own = marks.lane == lane
    pts, cls = marks.points[own], marks.cls[own]
    sel = ((pts[:, 1] - scene.lanes[lane][:, 1].mean()) * side > 0) & (np.abs(pts[:, 0]) < xmax)
    return cls[sel]


def test_marks_inferred_from_lane_areas():
    cfg = RenderConfig()
    # two lanes the same way (y = 0, 3.5), one the other way (y = -3.5)
    scene = lanes_scene([straight(0.0), straight(3.5), straight(-3.5)[::-1]])
    m = infer_marks(scene, cfg)

    def mid(lane, side):
        got = side_classes(m, scene, lane, side)
        assert len(got) > 40
        return got

    assert (mid(0, +1) == DASHED).all() and (mid(1, -1) == DASHED).all()  # shared, same direction
    assert (mid(1, +1) == SOLID).all()  # the road edge
    assert (mid(0, -1) == CENTRE).all() and (mid(2, +1) == CENTRE).all()  # opposite directions
    assert (mid(2, -1) == SOLID).all()
    assert not m.junction.any()
    runs, cls = m.runs(cfg.dash)
    dashes = [r for r, c in zip(runs, cls, strict=True) if c == DASHED]
    lengths = np.array([np.linalg.norm(np.diff(r, axis=0), axis=1).sum() for r in dashes])
    assert len(dashes) >= 10 and np.median(lengths) == pytest.approx(cfg.dash[0], abs=0.01)


def test_junction_lanes_have_no_marks_and_get_stop_lines():
    cfg = RenderConfig()
    # an approach lane ending at x = 0 that forks into a straight and a crossing connector, plus a
    # crossing road: the connectors overlap it, so they are junction lanes
    approach = straight(0.0, -40, 0)
    through = straight(0.0, 0, 20)
    left_turn = np.stack([np.linspace(0, 14, 20), 14 - np.sqrt(np.maximum(14**2 - np.linspace(0, 14, 20) ** 2, 0))], 1)
    cross = np.stack([np.full(20, 10.0), np.linspace(-20, 20, 20)], axis=1)
    scene = lanes_scene([approach, through, left_turn, cross], edges=[(0, 1), (0, 2)])
    m = infer_marks(scene, cfg)
    assert m.junction[1] and m.junction[2] and not m.junction[0]
    assert (m.cls[m.lane == 1] == NONE).all()
    stops = stop_lines(scene, m.junction, cfg)
    assert len(stops) == 1
    np.testing.assert_allclose(stops[0].mean(axis=0), [-cfg.stop_line_width / 2, 0.0], atol=1e-9)
    # a source's flags win over the inference
    flagged = lanes_scene([approach, through, left_turn, cross], edges=[(0, 1), (0, 2)], is_intersection=[0, 0, 0, 1])
    assert infer_marks(flagged, cfg).junction.tolist() == [False, False, False, True]
    assert len(stop_lines(flagged, infer_marks(flagged, cfg).junction, cfg)) == 0


def test_source_mark_types_are_used():
    cfg = RenderConfig()
    lane = straight(0.0)
    bounds = [(lane + [0, 1.75], "left", 0, "line_thin:dashed"), (lane - [0, 1.75], "right", 0, "virtual")]
    m = infer_marks(RoadScene(lane[None], np.zeros((0, 2), np.int64), bounds=bounds), cfg)
    assert (m.cls[m.part == 0] == DASHED).all()  # an edge by geometry, dashed by the source
    assert (m.cls[m.part == 1] == NONE).all()


def test_flat_polyline_helpers_match_per_line_results():
    rng = np.random.default_rng(4)
    lines = [np.cumsum(rng.normal(0, 3, (int(rng.integers(2, 9)), 2)), axis=0) for _ in range(6)]
    flat, counts = np.concatenate(lines), np.array([len(x) for x in lines])
    pts, n = resample_flat(flat, counts, 1.0)
    parts = np.split(pts, np.cumsum(n)[:-1])
    for line, got in zip(lines, parts, strict=True):
        np.testing.assert_allclose(got[[0, -1]], line[[0, -1]], atol=1e-9)  # both ends kept
        seg = np.linalg.norm(np.diff(got, axis=0), axis=1)
        total = np.linalg.norm(np.diff(line, axis=0), axis=1).sum()
        assert len(got) == max(2, int(np.ceil(total / 1.0)) + 1) and seg.max() <= 1.0 + 1e-9
    t = tangents_flat(flat, counts)
    np.testing.assert_allclose(np.linalg.norm(t, axis=1), 1.0)
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    d = flat[first + 1] - flat[first]
    np.testing.assert_allclose(t[first], d / np.linalg.norm(d, axis=1, keepdims=True))


def test_vehicles_stand_on_lanes_away_from_the_ego_and_hide_the_road():
    cfg = RenderConfig(vehicles=(6, 6))
    scene = lanes_scene([straight(0.0), straight(3.5), straight(-3.5)[::-1]])
    v = place_vehicles(scene, cfg, np.random.default_rng(0))
    assert 1 <= len(v) <= 6
    assert (np.hypot(v[:, 0] - 1.3, v[:, 1]) > cfg.ego_clearance).all()
    assert np.isin(np.round(v[:, 1], 6), [0.0, 3.5, -3.5]).all()
    ahead = np.array([[15.0, 0.0, 0.0, 4.5, 1.9, 1.5, 0.5]])
    views = vehicle_views(ahead, np.full((1, 3), 200.0), A)
    front, rear = 0, A.names.index("ring_rear_left")
    assert views.drawn[front, 0].sum() in (2, 3) and not views.drawn[rear].any()
    # in the picture: the road behind the car turns car-coloured in the front view
    img_car = render_frame(scene, A, RenderConfig(vehicles=(0, 0)), seed=5)
    px, _, _ = A.project(np.array([[15.0, 0.0, A.ground_z + 0.7]]))
    u, v_ = np.round(px[front, 0]).astype(int)
    assert img_car[front, v_, u].tolist() != [200, 200, 200]


def test_sky_above_the_horizon_and_padding():
    imgs = render_frame(lanes_scene([straight(0.0)]), A, PLAIN, seed=0)
    assert imgs.shape == (7, 256, 256, 3) and imgs.dtype == np.uint8
    assert (imgs[1:, 194:] == 0).all() and (imgs[0, :, 194:] == 0).all()  # zero padding, views top left
    top = imgs[1, 0, :256]  # a landscape view's top row: all sky, one colour
    assert (top == top[0]).all() and top[0].mean() > 100


def test_rendering_is_deterministic_by_seed():
    scene = lanes_scene([straight(0.0), straight(3.5)], edges=[])
    cfg = RenderConfig()
    a, b, c = (render_frame(scene, B, cfg, seed=s) for s in (7, 7, 8))
    np.testing.assert_array_equal(a, b)
    assert (a != c).any()
    empty = RoadScene(np.zeros((0, 20, 2)), np.zeros((0, 2), np.int64))
    assert render_frame(empty, B, cfg, seed=1).shape == (6, 128, 224, 3)
    assert draw_texture(empty, cfg, np.random.default_rng(0)).shape == cfg.texture_shape


@pytest.fixture(scope="module")
def carla_scenes(carla_small):
    """The first scenes of the real Town02 (validation) of the prepared CARLA fixture."""
    from litdata import StreamingDataset

    from topogpt.data.maps.shards import record_to_graph

    ds = StreamingDataset(str(carla_small / "validation"))
    return [record_to_graph(ds[i]) for i in range(0, min(len(ds), 60), 10)]


def test_real_carla_scenes_render_with_marks(carla_scenes):
    cfg = RenderConfig()
    counts = np.zeros(4, np.int64)
    for rec in carla_scenes[:6]:
        scene = RoadScene(rec.lanes, rec.edges)
        counts += np.bincount(infer_marks(scene, cfg).cls, minlength=4)
        imgs = render_frame(scene, A, cfg, seed=0)
        assert imgs.shape == (7, 256, 256, 3)
    # Town02: two-way streets (one lane each way) and junctions
    assert counts[SOLID] > 0 and counts[CENTRE] > 0 and counts[NONE] > 0
