"""Lane geometry has one owner (issue 28): the metrics, the renderer and LaneGraph take the resampler and the
Frechet distance from `topogpt.data.scene.geometry` and define none of their own; the box of the renderer and
of the point-level metrics is a `BEVGrid`."""

from __future__ import annotations

import ast
import inspect

import numpy as np
import pytest

import topogpt.data.cameras.marks as marks
import topogpt.data.cameras.render as render
import topogpt.data.scene.crop as crop
import topogpt.data.scene.geometry as geometry
import topogpt.data.scene.lane_graph as lane_graph
import topogpt.metrics.functional.lane_distances as lane_distances
import topogpt.metrics.functional.lane_level as lane_level
import topogpt.metrics.functional.lane_matching as lane_matching
from topogpt.data.cameras.render import RenderConfig
from topogpt.data.scene.bev import PAPER_BEV, BEVGrid
from topogpt.metrics.functional.point_level import PRESETS, PointLevelConfig, resolve_config

#: What only geometry.py may define.
OWNED = {
    "resample_lanes",
    "resample_polylines",
    "resample_flat",
    "arc_lengths",
    "discrete_frechet",
    "frechet_distance",
}
USERS = (lane_level, lane_matching, lane_distances, render, marks, lane_graph, crop)


def _defined(module) -> set[str]:
    return {n.name for n in ast.walk(ast.parse(inspect.getsource(module))) if isinstance(n, ast.FunctionDef)}


def test_the_metrics_import_the_resampler_and_frechet_from_geometry():
    assert lane_matching.resample_lanes is geometry.resample_lanes
    assert lane_distances.discrete_frechet is geometry.discrete_frechet
    assert lane_level.discrete_frechet is geometry.discrete_frechet  # re-exported, as before
    assert lane_level.resample_lanes_xy is lane_matching.resample_lanes_xy
    assert render.resample_flat is geometry.resample_flat and marks.resample_flat is geometry.resample_flat
    for module in USERS:
        assert not _defined(module) & OWNED, module.__name__
    for module in (lane_level, lane_matching, lane_distances, render, marks):
        assert "searchsorted" not in inspect.getsource(module), module.__name__  # no arc-length search of its own


def test_the_metrics_resampler_is_the_geometry_one_with_its_arc_sums():
    rng = np.random.default_rng(0)
    lanes = np.cumsum(rng.normal(0, 2, (30, 17, 3)), axis=1)
    want = geometry.resample_lanes(lanes, 11, arc="norm_per_line")
    np.testing.assert_array_equal(lane_level.resample_lanes_xy(lanes, 11), want)
    assert lane_level.resample_lanes_xy(np.zeros((0, 5, 3)), 11).shape == (0, 11, 3)


@pytest.mark.parametrize("arc", ["hypot", "norm", "norm_per_line"])
def test_arc_conventions_agree_up_to_rounding(arc):
    rng = np.random.default_rng(1)
    polys = [np.cumsum(rng.normal(0, 3, (int(rng.integers(2, 12)), 3)), axis=0) for _ in range(20)]
    polys[3][:] = polys[3][0]  # a zero-length polyline
    flat = np.concatenate(polys)
    offsets = np.concatenate([[0], np.cumsum([len(p) for p in polys])])
    got = geometry.resample_polylines(flat, offsets, 9, arc=arc)
    for p, g in zip(polys, got, strict=True):  # each polyline alone, plainly
        seg = np.sqrt((np.diff(p[:, :2], axis=0) ** 2).sum(1))
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        want = np.stack([np.interp(np.linspace(0, cum[-1], 9), cum, p[:, c]) for c in range(3)], axis=1)
        if cum[-1] == 0:
            want[:] = p[0]
        np.testing.assert_allclose(g, want, atol=1e-9)
        np.testing.assert_array_equal(g[[0, -1]], p[[0, -1]])


def _textbook_frechet(d: np.ndarray) -> float:
    ca = np.full(d.shape, np.inf)
    for i in range(d.shape[0]):
        for j in range(d.shape[1]):
            prev = (
                0.0
                if i == j == 0
                else min(
                    ca[i - 1, j] if i else np.inf,
                    ca[i, j - 1] if j else np.inf,
                    ca[i - 1, j - 1] if i and j else np.inf,
                )
            )
            ca[i, j] = max(prev, d[i, j])
    return float(ca[-1, -1])


@pytest.mark.parametrize("k1,k2", [(11, 11), (3, 7), (7, 3), (1, 4), (4, 1), (1, 1)])
def test_the_one_frechet_is_the_textbook_recursion(k1, k2):
    rng = np.random.default_rng(k1 * 10 + k2)
    d = rng.integers(0, 5, (25, k1, k2)).astype(np.float64)  # many ties
    want = [_textbook_frechet(x) for x in d]
    np.testing.assert_array_equal(geometry.discrete_frechet(d), want)
    np.testing.assert_array_equal(geometry.frechet_distance(None, None, dist=d.astype(np.float32)), want)
    assert geometry.frechet_distance(None, None, dist=d.astype(np.float32)).dtype == np.float32


def test_render_and_point_level_configs_take_a_bev_grid():
    assert RenderConfig().bev is PAPER_BEV and PointLevelConfig().bev is PAPER_BEV
    half = BEVGrid((-26.0, 26.0), (-16.0, 16.0), (80, 128))
    cfg = RenderConfig(bev=half)
    assert (cfg.x_range, cfg.y_range, cfg.texture_shape) == ((-26.0, 26.0), (-16.0, 16.0), (256, 416))
    assert RenderConfig(bev={"x_range": [-26, 26]}).bev == BEVGrid(x_range=(-26.0, 26.0))  # YAML / dicts
    assert PRESETS["cgnet_reference"].bev == BEVGrid(x_range=(-15.0, 15.0), y_range=(-30.0, 30.0))
    assert resolve_config(bev={"x_range": [-10, 10]}).bev.x_range == (-10.0, 10.0)
    for bad in (lambda: RenderConfig(bev={"x_range": (5, 5)}), lambda: resolve_config(bev={"y_range": (1, 0)})):
        with pytest.raises(ValueError, match="empty or malformed box"):
            bad()
    for cls in (RenderConfig, PointLevelConfig):  # the box is not copied field by field any more
        names = set(cls.__dataclass_fields__)
        assert "bev" in names and not names & {"x_range", "y_range", "bev_x", "bev_y"}
