import numpy as np

from tests.graphs import inside_graph
from topogpt.data.batches.augment import ConditionDegradation, GlobalAugment
from topogpt.data.batches.pipeline import SampleBuilder
from topogpt.data.scene.bev import PAPER_BEV
from topogpt.data.scene.examples import example_graphs
from topogpt.data.scene.lane_graph import LaneGraph
from topogpt.data.scene.raster import Rasterizer, rasterize
from topogpt.data.scene.tokenizer import LaneTokenizer


def _scenes():
    return example_graphs()[::2] + [inside_graph(s) for s in range(6)] + [LaneGraph.empty()]


def test_union_and_split_round_trip():
    gs = _scenes()
    u = LaneGraph.union(gs)
    assert u.num_lanes == sum(g.num_lanes for g in gs)
    back = u.split(len(gs))
    for a, b in zip(gs, back, strict=False):
        assert a.allclose(b, atol=0)


def test_batched_steps_equal_the_per_scene_steps():
    gs = _scenes()
    n = len(gs)
    aug = GlobalAugment()
    mirror, theta, shift = aug.sample(np.random.default_rng(0), n)
    box = (PAPER_BEV.x_range, PAPER_BEV.y_range)  # the augmentation does not crop; the SampleBuilder does
    union_aug = aug.apply_union(LaneGraph.union(gs), mirror, theta, shift).crop(*box).split(n)
    for i, g in enumerate(gs):
        one = aug.apply(g, bool(mirror[i]), float(theta[i]), tuple(shift[i])).crop(*box)
        assert one.allclose(union_aug[i], atol=1e-4)
    tok = LaneTokenizer()
    ids, mask = tok.encode_batch(union_aug)
    for i, g in enumerate(union_aug):
        single = tok.encode(g)
        assert np.array_equal(ids[i, : len(single)], single) and mask[i].sum() == len(single)
    r = Rasterizer()
    assert np.array_equal(r.union(LaneGraph.union(union_aug), n), np.stack([rasterize(g) for g in union_aug]))


def test_scene_pipeline_batch_contract_and_reproducibility():
    gs = _scenes()
    pipe = SampleBuilder(augment=GlobalAugment(), degradation=ConditionDegradation(p_null=0.3), max_length=602)
    a = pipe(gs, np.random.default_rng(1))
    b = pipe(gs, np.random.default_rng(1))
    n = len(gs)
    assert a["tokens"].shape == (n, 602) and a["tokens"].dtype == np.int64
    assert a["token_mask"].dtype == bool and a["raster"].shape == (n, 2, 160, 256) and a["raster"].dtype == np.float32
    assert a["null_condition"].shape == (n,) and len(a["graph"]) == n
    assert np.array_equal(a["tokens"], b["tokens"]) and np.array_equal(a["raster"], b["raster"])
    tok = pipe.tokenizer
    full = np.stack([rasterize(g) for g in a["graph"]])
    assert np.array_equal(a["raster"], full)  # the raster is the target's: degradation never reaches it
    cond = a["condition"]
    assert cond.shape == a["raster"].shape and np.array_equal(cond, b["condition"])
    assert not np.array_equal(cond, full)  # ... it went to the condition
    for i, g in enumerate(a["graph"]):
        # Targets keep every lane of the augmented scene; null conditions draw nothing.
        assert np.array_equal(a["tokens"][i, : a["token_mask"][i].sum()], tok.encode(g))
        if a["null_condition"][i]:
            assert not cond[i].any()
    # The condition never draws more than the target has.
    assert (cond != 0).any(1).sum() <= (full != 0).any(1).sum()


def test_scene_pipeline_without_augmentation_is_plain_encoding():
    gs = _scenes()
    out = SampleBuilder()(gs, np.random.default_rng(0))
    tok = LaneTokenizer()
    ids, mask = tok.encode_batch(gs)
    assert np.array_equal(out["tokens"], ids) and np.array_equal(out["token_mask"], mask)
    assert np.array_equal(out["raster"], np.stack([rasterize(g) for g in gs]))
    assert not out["null_condition"].any() and "condition" not in out
