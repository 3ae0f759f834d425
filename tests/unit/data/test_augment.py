import numpy as np
import pytest

from tests.graphs import inside_graph
from topogpt.data.batches.augment import ConditionDegradation, GlobalAugment
from topogpt.data.scene.bev import PAPER_BEV, BEVGrid
from topogpt.data.scene.examples import example_graphs
from topogpt.data.scene.raster import occupancy, rasterize
from topogpt.data.scene.tokenizer import LaneTokenizer


def test_global_augment_is_seeded_and_reproducible():
    g = example_graphs()[0]
    aug = GlobalAugment()
    a = aug(g, np.random.default_rng(7))
    b = aug(g, np.random.default_rng(7))
    c = aug(g, np.random.default_rng(8))
    assert a.allclose(b, atol=0)
    assert not (a.lanes.shape == c.lanes.shape and np.allclose(a.lanes, c.lanes))


def test_global_augment_stays_in_range_and_keeps_topology_consistent():
    aug = GlobalAugment(max_rotation=np.pi, max_translation=(20.0, 10.0))
    rng = np.random.default_rng(0)
    for seed in range(30):
        g = aug(inside_graph(seed, n_chains=6), rng).crop(PAPER_BEV.x_range, PAPER_BEV.y_range)
        if g.num_lanes:
            assert (np.abs(g.lanes[..., 0]) <= 52).all() and (np.abs(g.lanes[..., 1]) <= 32).all()
        for a, b in g.edges.tolist():
            assert np.allclose(g.lanes[a, -1], g.lanes[b, 0], atol=1e-5)


def test_global_augment_parameters_apply_in_order():
    g = example_graphs()[4]
    aug = GlobalAugment()
    mirror, theta, t = True, 0.1, (1.0, -0.5)
    expected = g.mirror().transform(theta, t)  # the augmentation no longer crops: its caller does
    assert aug.apply(g, mirror, theta, t).allclose(expected, atol=0)
    box = (PAPER_BEV.x_range, PAPER_BEV.y_range)
    assert aug.apply(g, mirror, theta, t).crop(*box).allclose(expected.crop(*box), atol=0)
    assert aug.apply(g, False, 0.0, (0.0, 0.0)).allclose(g, atol=0)


def test_raster_and_tokens_of_an_augmented_graph_agree():
    """Both come from the same augmented LaneGraph, so decoded tokens land on the raster's lanes."""
    tok = LaneTokenizer(BEVGrid(n_bins_x=256, n_bins_y=256))
    aug = GlobalAugment()
    rng = np.random.default_rng(3)
    for g in example_graphs()[::3]:
        a = aug(g, rng).crop(tok.bev.x_range, tok.bev.y_range)  # as the SampleBuilder crops
        occ = occupancy(rasterize(a))
        dec = occupancy(rasterize(tok.decode(tok.encode(a))))
        grown = np.zeros_like(occ)
        pad = np.pad(occ, 3)  # 3 px ~ 1.2 m: Bezier fit + quantisation error
        for dr in range(-3, 4):
            for dc in range(-3, 4):
                grown |= pad[3 + dr : 3 + dr + occ.shape[0], 3 + dc : 3 + dc + occ.shape[1]]
        assert (dec & grown).sum() / dec.sum() > 0.95


def test_condition_degradation_never_touches_the_target():
    g = example_graphs()[0]
    cd = ConditionDegradation(p_null=0.3, max_drop_rate=0.5)
    rng = np.random.default_rng(0)
    nulls, kept_share = 0, []
    for _ in range(400):
        c = cd(g, rng)
        assert c.graph.num_lanes == int(c.kept.sum())
        assert np.array_equal(c.graph.lanes, g.lanes[c.kept])
        if c.null:
            nulls += 1
            assert c.graph.num_lanes == 0 and not rasterize(c.graph).any()
        else:
            kept_share.append(c.kept.mean())
    assert 0.22 < nulls / 400 < 0.38
    # r ~ U(0, 0.5) -> on average 75 % of the lanes stay drawn
    assert 0.70 < np.mean(kept_share) < 0.80
    assert g.num_lanes == 44  # the input graph itself is untouched


def test_condition_degradation_disabled_and_seeded():
    g = example_graphs()[1]
    off = ConditionDegradation(enabled=False)
    c = off(g, np.random.default_rng(0))
    assert not c.null and c.kept.all() and c.graph is g
    cd = ConditionDegradation()
    a, b = cd(g, np.random.default_rng(5)), cd(g, np.random.default_rng(5))
    assert np.array_equal(a.kept, b.kept) and a.null == b.null


@pytest.mark.parametrize("kw", [{"p_null": 1.5}, {"max_drop_rate": -0.1}])
def test_condition_degradation_rejects_bad_rates(kw):
    with pytest.raises(ValueError):
        ConditionDegradation(**kw)


def test_global_augment_rejects_bad_settings():
    with pytest.raises(ValueError):
        GlobalAugment(p_mirror=2.0)
