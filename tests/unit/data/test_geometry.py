import numpy as np
import pytest

from topogpt.data.scene.geometry import (
    chamfer_distance,
    cumulative_length,
    evaluate_bezier,
    fit_bezier,
    frechet_distance,
    resample_lanes,
    resample_polylines,
)


def _frechet_reference(a: np.ndarray, b: np.ndarray) -> float:
    """Textbook Eiter-Mannila recursion, one pair at a time."""
    d = np.linalg.norm(a[:, None] - b[None], axis=-1)
    ca = np.full(d.shape, np.inf)
    for i in range(d.shape[0]):
        for j in range(d.shape[1]):
            if i == 0 and j == 0:
                ca[i, j] = d[0, 0]
                continue
            prev = min(
                ca[i - 1, j] if i else np.inf,
                ca[i, j - 1] if j else np.inf,
                ca[i - 1, j - 1] if i and j else np.inf,
            )
            ca[i, j] = max(prev, d[i, j])
    return float(ca[-1, -1])


def test_resample_uniform_spacing_and_exact_endpoints():
    rng = np.random.default_rng(1)
    lanes = np.cumsum(rng.uniform(0.1, 3.0, (7, 13, 2)), axis=1)
    out = resample_lanes(lanes, 20)
    seg = np.linalg.norm(np.diff(out, axis=1), axis=-1)
    # Spacing along the original polyline is uniform: cumulative length hits the targets.
    total = cumulative_length(lanes)[:, -1]
    assert np.allclose(cumulative_length(out)[:, -1], total, rtol=0.05)
    assert (seg <= total[:, None] / 19 + 1e-9).all()
    assert np.array_equal(out[:, 0], lanes[:, 0]) and np.array_equal(out[:, -1], lanes[:, -1])


def test_resample_polylines_of_different_lengths():
    a = np.array([[0.0, 0.0], [10.0, 0.0]])
    b = np.array([[0.0, 0.0], [0.0, 2.0], [0.0, 4.0], [3.0, 4.0]])
    out = resample_polylines(np.concatenate([a, b]), np.array([0, 2, 6]), 3)
    assert np.allclose(out[0], [[0, 0], [5, 0], [10, 0]])
    assert np.allclose(out[1], [[0, 0], [0, 3.5], [3, 4]])


def test_resample_rejects_one_point_polylines():
    with pytest.raises(ValueError, match=">= 2 points"):
        resample_polylines(np.zeros((3, 2)), np.array([0, 1, 3]), 5)


def test_bezier_fit_recovers_exact_control_points():
    rng = np.random.default_rng(2)
    ctrl = rng.uniform(-40, 40, (50, 4, 2))
    t = np.sort(rng.uniform(0, 1, (50, 20)), axis=1)
    t[:, 0], t[:, -1] = 0, 1
    pts = evaluate_bezier(ctrl, t)
    assert np.abs(fit_bezier(pts, t=t) - ctrl).max() < 1e-5
    uniform = evaluate_bezier(ctrl, 20)
    assert np.abs(fit_bezier(uniform, param="uniform") - ctrl).max() < 1e-5


def test_bezier_fit_straight_lines_have_zero_error():
    p0 = np.array([[-30.0, 5.0], [2.0, -7.0]])
    p1 = np.array([[25.0, 17.0], [2.0, 20.0]])
    lines = p0[:, None] + np.linspace(0, 1, 20)[None, :, None] * (p1 - p0)[:, None]
    for param in ("uniform", "chord", "refined"):
        ctrl = fit_bezier(lines, param=param)
        assert np.abs(evaluate_bezier(ctrl, 20) - lines).max() < 1e-9
        assert np.abs(ctrl[:, [0, 3]] - lines[:, [0, -1]]).max() == 0.0


def test_bezier_fit_fixes_endpoints_and_fits_curves_well():
    from tests.graphs import random_graph

    g = random_graph(3, n_chains=8)
    ctrl = fit_bezier(g.lanes)
    assert np.array_equal(ctrl[:, 0], g.lanes[:, 0]) and np.array_equal(ctrl[:, 3], g.lanes[:, -1])
    dense = evaluate_bezier(ctrl, 400)
    err = np.linalg.norm(g.lanes[:, :, None] - dense[:, None], axis=-1).min(-1)
    assert err.mean() < 0.05


def test_frechet_matches_reference_and_is_directional():
    rng = np.random.default_rng(4)
    a, b = rng.normal(size=(30, 7, 2)), rng.normal(size=(30, 5, 2))
    ours = frechet_distance(a, b)
    ref = [_frechet_reference(x, y) for x, y in zip(a, b, strict=False)]
    assert np.allclose(ours, ref)
    line = np.stack([np.linspace(0, 10, 11), np.zeros(11)], -1)[None]
    assert frechet_distance(line, line)[0] == 0.0
    assert np.isclose(frechet_distance(line, line[:, ::-1])[0], 10.0)


def test_chamfer_hand_computed():
    a = np.array([[[0.0, 0.0], [1.0, 0.0]]])
    b = np.array([[[0.0, 1.0], [1.0, 1.0], [5.0, 1.0]]])
    # a->b: 1, 1 (mean 1); b->a: 1, 1, sqrt(17) (mean (2 + sqrt 17) / 3)
    expected = 0.5 * (1.0 + (2 + np.sqrt(17)) / 3)
    assert np.isclose(chamfer_distance(a, b)[0], expected)
