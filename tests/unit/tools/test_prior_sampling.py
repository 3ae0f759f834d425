"""Sampling from the prior (seeded draws, every sample parses), the plausibility statistics and distances, and the
prior's value against a reader with no prior (`prior.prior_value`)."""

import numpy as np
import pytest

from tests.unit.tools import random_prior_checkpoint
from topogpt.data.scene.lane_graph import LaneGraph
from topogpt.tools import plausibility, prior

NO_EDGES = np.zeros((0, 2), np.int64)


@pytest.fixture(scope="module")
def module(tmp_path_factory):
    """A random-init debug prior, loaded the way the CLI loads one."""
    path = random_prior_checkpoint(tmp_path_factory.mktemp("prior_sampling") / "random.ckpt", max_lanes=6)
    return prior.load_prior(str(path))


def same(a: LaneGraph, b: LaneGraph) -> bool:
    return a.lanes.shape == b.lanes.shape and np.array_equal(a.lanes, b.lanes)


def test_seeded_draws_differ_across_seeds_and_every_sample_parses(module):
    """A random-init prior ends a scene with probability 1/2 at every SEP slot, so some draws are empty scenes
    (alike whatever the seed); every non-empty draw differs from the other seed's."""
    a = prior.unconditional(module, 8, temperature=1.0, generator=prior.sampler(module, 0))
    again = prior.unconditional(module, 8, temperature=1.0, generator=prior.sampler(module, 0))
    b = prior.unconditional(module, 8, temperature=1.0, generator=prior.sampler(module, 1))
    assert all(same(x, y) for x, y in zip(a, again, strict=True))  # a seed gives the same draws
    assert sum(g.num_lanes > 0 for g in a) >= 2
    assert not any(same(x, y) for x, y in zip(a, b, strict=True) if x.num_lanes or y.num_lanes)  # another seed
    (x0, x1), (y0, y1) = module.bev.x_range, module.bev.y_range
    for g in a + b:
        assert isinstance(g, LaneGraph) and plausibility.is_valid(g) and g.num_lanes <= 6
        assert g.num_lanes == 0 or (g.lanes[..., 0].min() >= x0 - 1e-3 and g.lanes[..., 0].max() <= x1 + 1e-3)
        assert g.num_lanes == 0 or (g.lanes[..., 1].min() >= y0 - 1e-3 and g.lanes[..., 1].max() <= y1 + 1e-3)


def test_draws_of_one_condition_differ(module):
    t = np.linspace(-10.0, 10.0, 11)
    scene = LaneGraph(lanes=np.stack([t, 0 * t], -1)[None].astype(np.float32), edges=NO_EDGES)
    (draws,) = prior.draw(module, [scene], [np.ones(1, bool)], 6, top_k=100, generator=prior.sampler(module, 0))
    assert len(draws) == 6 and all(plausibility.is_valid(g) for g in draws)
    full = [g for g in draws if g.num_lanes]
    assert len(full) >= 2 and not any(same(full[i], full[j]) for i in range(len(full)) for j in range(i))
    greedy = prior.draw(module, [scene], [np.ones(1, bool)], 2, temperature=0.0)[0]
    assert same(greedy[0], greedy[1])  # temperature 0: greedy, every draw alike


def fork_scene() -> LaneGraph:
    """a -> {b, c} (a fork), b and d -> e (a merge): 5 lanes, all straight but c, a quarter circle of radius 10 m."""
    t = np.linspace(0.0, 1.0, 21)[:, None]
    a = np.hstack([-20 + 20 * t, 0 * t])
    b = np.hstack([20 * t, 0 * t])
    phi = t[:, 0] * np.pi / 2
    c = np.stack([10 * np.sin(phi), 10 - 10 * np.cos(phi)], -1)
    d = np.hstack([20 * t, -5 + 5 * t])
    e = np.hstack([20 + 10 * t, 0 * t])
    lanes = np.stack([a, b, c, d, e]).astype(np.float32)
    return LaneGraph(lanes=lanes, edges=np.array([[0, 1], [0, 2], [1, 4], [3, 4]]))


def test_scene_statistics_of_a_known_scene():
    g = fork_scene()
    s = plausibility.scene_statistics([g, LaneGraph(lanes=np.zeros((0, 2, 2), np.float32), edges=NO_EDGES)])
    assert s["lanes_per_scene"].tolist() == [5, 0]
    assert s["forks_per_scene"].tolist() == [1, 0] and s["merges_per_scene"].tolist() == [1, 0]
    assert s["edges_per_scene"].tolist() == [4, 0]
    np.testing.assert_allclose(s["lane_length"], [20, 20, 5 * np.pi, np.hypot(20, 5), 10], rtol=2e-3)
    # 1 / radius on the arc, less the half segment at either end that the K - 2 turning angles leave out
    np.testing.assert_allclose(s["lane_curvature"], [0, 0, 0.1 * 19 / 20, 0, 0], atol=1e-4)
    assert list(s) == list(plausibility.STATISTICS)


def test_distances_and_the_table():
    g = fork_scene()
    real = [g, g.subset(np.array([True, True, False, False, True]))]  # 5 and 3 lanes
    same_scores = plausibility.plausibility(real, real, reference=real)
    for row in same_scores["statistics"].values():
        assert row["w1"] == 0.0 and row["reference_w1"] == 0.0
    fewer = plausibility.plausibility([r.subset(np.arange(r.num_lanes) < 2) for r in real], real)
    lps = fewer["statistics"]["lanes_per_scene"]
    assert lps["w1"] == pytest.approx(2.0) and lps["w1_over_std"] == pytest.approx(2.0)  # 2 lanes fewer, std 1
    assert fewer["valid_share"] == 1.0 and fewer["num_samples"] == 2
    broken = LaneGraph(lanes=g.lanes, edges=g.edges, skips={"degenerate_lanes": 1})
    assert plausibility.plausibility([broken, g], real)["valid_share"] == 0.5
    table = plausibility.format_table(same_scores)
    assert table.count("\n| lane") == 3 and "reference W1" in table and "valid graphs: 100.0 %" in table


def test_plot_histograms_writes_one_png(tmp_path):
    import cv2

    real = [fork_scene()] * 3
    scores = plausibility.plausibility(real[:1], real)
    stats = plausibility.scene_statistics(real[:1]), plausibility.scene_statistics(real)
    path = plausibility.plot_histograms(*stats, scores, tmp_path / "sub" / "p.png", panel=(120, 200), cols=3)
    img = cv2.imread(str(path))
    assert img.shape == (360, 600, 3)  # 6 statistics + the legend, 3 per row


def test_prior_value_scores_the_removed_lanes_for_prior_and_reader(module, monkeypatch):
    """The fork a -> {b, c} with c removed from the raster, and a lone lane drawn twice (once drawn, once removed):
    the reader of the raster finds the removed copy of the lone lane only (1 of the 2 removed lanes); a prior that
    returns the whole scene finds both: ratio 2."""
    x1, y1 = module.bev.x_range[1] / 2, module.bev.y_range[1] / 2
    t = np.linspace(0.0, 1.0, 11)[:, None]
    a = np.hstack([-x1 + x1 * t, 0 * t])
    b = np.hstack([x1 * t, 0 * t])
    c = np.hstack([x1 * t, y1 * t**2])
    lone = np.hstack([-x1 + 2 * x1 * t, -y1 + 0 * t])
    gt = LaneGraph(lanes=np.stack([a, b, c, lone, lone]).astype(np.float32), edges=np.array([[0, 1], [0, 2]]))
    keep = np.array([True, True, False, True, False])
    monkeypatch.setattr(prior, "reconstruct", lambda module, graphs, keeps, null=False: [gt] * len(graphs))
    monkeypatch.setattr(prior, "degrade", lambda graphs, drop, seed: [keep] * len(graphs))
    rows = prior.reconstruction_scores(module, [gt], [0.5])
    assert rows[0]["undrawn_recall"] == 1.0 and rows[0]["reader_undrawn_recall"] == 0.5
    (value,) = prior.prior_value(rows)
    assert value["prior_removed_recall"] == 1.0 and value["reader_removed_recall"] == 0.5 and value["ratio"] == 2.0
    assert value["drawn_share"] == pytest.approx(0.6)
    assert value["reader_M-R"] == pytest.approx(0.2)  # all lanes: the reader finds the drawn lone lane only
    assert "2.00x" in prior.format_value([value])
    assert prior.prior_value([{**rows[0], "reader_undrawn_recall": 0.0}])[0]["ratio"] is None
    assert prior.prior_value([{k: v for k, v in rows[0].items() if "undrawn" not in k}]) == []
