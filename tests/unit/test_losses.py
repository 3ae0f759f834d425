"""topogpt.losses: Gaussian point targets, the token loss and the endpoint loss (trained through a PretrainModule)."""

import numpy as np
import pytest
import torch

from topogpt.data.scene.bev import PAPER_BEV
from topogpt.data.scene.examples import example_graphs
from topogpt.data.scene.lane_graph import LaneGraph
from topogpt.data.scene.raster import rasterize_batch
from topogpt.data.scene.tokenizer import LaneTokenizer
from topogpt.lightning import PretrainModule
from topogpt.losses import joint_tokens, point_targets, token_loss

TOKENIZER = dict(max_lanes=12)


def small_graphs() -> list[LaneGraph]:
    return [g for g in example_graphs() if g.num_lanes <= 12][:4]


def make_batch(graphs: list[LaneGraph]) -> dict:
    ids, mask = LaneTokenizer(**TOKENIZER).encode_batch(graphs)
    return {
        "tokens": torch.from_numpy(ids),
        "token_mask": torch.from_numpy(mask),
        "raster": torch.from_numpy(rasterize_batch(graphs)),
        "null_condition": torch.zeros(len(graphs), dtype=torch.bool),
    }


def test_point_targets_spread_over_neighbouring_cells():
    bev = PAPER_BEV  # 64 x 64 bins: 1.65 m x 1.02 m
    nx = bev.n_bins_x
    inner, corner = 4 + 10 * nx + 5, 4 + 63 * nx + 63
    ids, w = point_targets(torch.tensor([2, inner, corner, 3]), 0.75, bev)
    torch.testing.assert_close(w.sum(1), torch.ones(4))
    for row in (0, 3):  # SEP / EOS: one-hot on themselves
        assert w[row].max() == 1.0 and ids[row][w[row].argmax()] == (2 if row == 0 else 3)
    q = ids[1] - 4
    dx, dy = q % nx - 5, q // nx - 10
    assert ids[1][w[1].argmax()] == inner  # the target cell weighs most
    d = torch.sqrt((dx * bev.bin_size[0]) ** 2 + (dy * bev.bin_size[1]) ** 2).float()
    order = torch.argsort(d)
    assert (w[1][order].diff() <= 1e-7).all()  # weights fall with the distance in metres
    assert dx.abs().max() == 1 and dy.abs().max() == 2  # ceil(2 sigma / bin) cells on each axis
    # at the grid's corner, no weight leaves the grid
    qc = ids[2][w[2] > 0] - 4
    assert ((qc % nx) <= 63).all() and ((qc // nx) <= 63).all() and int((w[2] > 0).sum()) < int((w[1] > 0).sum())


def test_token_loss_is_the_cross_entropy_one_hot_and_its_soft_twin_with_sigma():
    logits, target = torch.randn(5, PAPER_BEV.vocab_size), torch.tensor([2, 100, 4000, 3, 7])
    torch.testing.assert_close(token_loss(logits, target, PAPER_BEV), torch.nn.functional.cross_entropy(logits, target))
    ids, w = point_targets(target, 0.75, PAPER_BEV)
    soft = -(w * logits.log_softmax(-1).gather(1, ids)).sum(1).mean()
    torch.testing.assert_close(token_loss(logits, target, PAPER_BEV, 0.75), soft)
    empty = token_loss(torch.zeros(0, 10, requires_grad=True), torch.zeros(0, dtype=torch.long), PAPER_BEV)
    assert float(empty) == 0.0


def endpoint_module(tokenizer: dict | None = None, **kw) -> PretrainModule:
    return PretrainModule("topogpt-debug", point_heads={"pointer_dim": 8}, tokenizer=tokenizer or TOKENIZER, **kw)


@pytest.mark.parametrize("point_order", ["paper", "ends_first"])
def test_endpoint_loss_scores_each_lanes_start_and_end_cell(point_order):
    """Against a hand count from the graphs: every lane's start and end cell (taken from the lane's own points, so
    either token order), rows with a null condition out."""
    torch.manual_seed(0)
    tokenizer = {**TOKENIZER, "point_order": point_order}
    module = endpoint_module(tokenizer, endpoint_loss_weight=1.0).eval()
    graphs = small_graphs()
    ids, _ = LaneTokenizer(**tokenizer).encode_batch(graphs)
    batch = {**make_batch(graphs), "tokens": torch.from_numpy(ids)}
    tok = module.tokenizer
    cells = torch.randn(len(graphs), 64 * 64, 8)
    logp = module.endpoint_loss.head(cells).log_softmax(dim=1)  # (B, C, 2)
    expected, n = 0.0, 0
    for b, g in enumerate(graphs):
        info = tok.encode_with_info(g)
        assert len(info.order) == g.num_lanes
        lanes = g.lanes[info.order]  # (M, K, 2) in sequence order
        for kind, end in ((0, 0), (1, -1)):
            q, _ = tok.bev.quantize(lanes[:, end])
            expected -= logp[b, torch.from_numpy(tok.bev.bins_to_tokens(q) - 4), kind].sum().item()
            n += len(lanes)
    got = module.endpoint_loss(cells, batch["tokens"])
    assert got.item() == pytest.approx(expected / n, rel=1e-5)
    null = torch.tensor([True] + [False] * (len(graphs) - 1))
    rest = module.endpoint_loss(cells[1:], batch["tokens"][1:])
    assert module.endpoint_loss(cells, batch["tokens"], null).item() == pytest.approx(rest.item(), rel=1e-5)
    assert module.endpoint_loss(cells, batch["tokens"], torch.ones(len(graphs), dtype=torch.bool)).item() == 0.0


def test_endpoint_loss_trains_the_cells_and_leaves_the_token_loss_alone():
    torch.manual_seed(0)
    plain = endpoint_module().eval()
    torch.manual_seed(0)
    aux = endpoint_module(endpoint_loss_weight=0.5, point_label_sigma=0.75)
    assert plain.endpoint_loss is None and not any(k.startswith("endpoint_loss") for k in plain.state_dict())
    batch = make_batch(small_graphs())
    assert torch.allclose(aux.eval().losses(batch)["loss"], plain.losses(batch)["loss"])  # val/loss: tokens only
    out = aux.train().losses(batch, train=True)
    total = aux.training_step(batch, 0)
    assert total.item() == pytest.approx(out["loss"].item() + 0.5 * out["endpoint"].item(), rel=1e-5)
    opt = torch.optim.AdamW(aux.parameters(), lr=3e-3)
    first = out["endpoint"].item()
    for _ in range(8):
        opt.zero_grad()
        aux.training_step(batch, 0).backward()
        opt.step()
    last = aux.losses(batch, train=True)["endpoint"].item()
    assert last < first - 0.5, (first, last)
    assert aux.encoder.cnn[0].conv1.weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="point_heads"):
        PretrainModule("topogpt-debug", tokenizer=TOKENIZER, endpoint_loss_weight=1.0)
    with pytest.raises(ValueError, match="endpoint_loss_weight"):
        endpoint_module(endpoint_loss_weight=-1.0)


@pytest.mark.parametrize("point_order", ["paper", "ends_first"])
def test_joint_tokens_are_the_endpoints_a_graph_edge_shares(point_order):
    """A hand graph: A runs into B and C (a fork), D runs into A, E stands alone. The joint tokens are A's start
    and end, B's, C's and D's shared ends; nothing of E, no SEP / SOS / EOS / PAD, no slot of a padded row."""
    lanes = np.array(
        [
            [[0.0, 0.0], [10.0, 0.0]],  # A
            [[10.0, 0.0], [20.0, 0.0]],  # B, A's successor
            [[10.0, 0.0], [20.0, 6.0]],  # C, A's other successor
            [[-12.0, 0.0], [0.0, 0.0]],  # D, A's predecessor
            [[-20.0, 12.0], [-8.0, 12.0]],  # E, alone
        ]
    )
    lanes = np.stack([np.linspace(a, b, 20) for a, b in lanes])  # (5, 20, 2)
    graph = LaneGraph(lanes, [(0, 1), (0, 2), (3, 0)], name="hand")
    tok = LaneTokenizer(**TOKENIZER, point_order=point_order)
    info = tok.encode_with_info(graph)
    ids, _ = tok.encode_batch([graph, LaneGraph(lanes[4:], name="alone")])
    got = joint_tokens(torch.from_numpy(ids), tok).numpy()  # (2, T)
    has_pred, has_succ = np.isin(np.arange(5), [1, 2, 0]), np.isin(np.arange(5), [0, 3])
    want = np.zeros_like(got)
    for pos, lane in enumerate(info.order):  # sequence position -> graph lane
        want[0, 1 + 5 * pos + 1] = has_pred[lane]
        want[0, 1 + 5 * pos + 1 + tok.end_slot] = has_succ[lane]
    np.testing.assert_array_equal(got, want)
    assert got[0].sum() == 5 and not got[1].any()


def test_joint_tokens_on_real_scenes_count_the_lanes_with_a_predecessor_and_with_a_successor():
    """On the embedded Lanelet2 scenes every graph edge's two lanes share a quantised endpoint, so the joint starts
    are the lanes with a predecessor and the joint ends those with a successor."""
    graphs = small_graphs()
    tok = LaneTokenizer(**TOKENIZER, point_order="ends_first")
    ids, _ = tok.encode_batch(graphs)
    got = joint_tokens(torch.from_numpy(ids), tok)
    assert sum(len(g.edges) for g in graphs) > 0
    for b, g in enumerate(graphs):
        want = len(np.unique(g.edges[:, 1])) + len(np.unique(g.edges[:, 0])) if len(g.edges) else 0
        assert int(got[b].sum()) == want, g.name


def test_token_loss_with_weights_is_the_weighted_mean():
    logits, target = torch.randn(4, PAPER_BEV.vocab_size), torch.tensor([2, 100, 4000, 7])
    per = torch.nn.functional.cross_entropy(logits, target, reduction="none")
    w = torch.tensor([1.0, 4.0, 1.0, 4.0])
    torch.testing.assert_close(token_loss(logits, target, PAPER_BEV, weight=w), (w * per).sum() / w.sum())
    torch.testing.assert_close(
        token_loss(logits, target, PAPER_BEV, 0.75, torch.ones(4)), token_loss(logits, target, PAPER_BEV, 0.75)
    )


def test_joint_loss_weight_weighs_the_joint_tokens_in_training_only():
    torch.manual_seed(0)
    module = endpoint_module(joint_loss_weight=4.0).eval()
    batch = make_batch(small_graphs())
    tokens, target = batch["tokens"], batch["tokens"][:, 1:]
    valid = batch["token_mask"][:, 1:].bool() & (target != module.tokenizer.pad_id)
    out = module.losses(batch, train=True)
    per = torch.nn.functional.cross_entropy(out["logits"].float(), target[valid], reduction="none")
    joint = joint_tokens(tokens, module.tokenizer)[:, 1:][valid]
    assert 0 < int(joint.sum()) < len(joint)
    w = 1.0 + 3.0 * joint.float()
    assert out["loss"].item() == pytest.approx(((w * per).sum() / w.sum()).item(), rel=1e-5)
    assert module.losses(batch)["loss"].item() == pytest.approx(per.mean().item(), rel=1e-5)  # val/loss: unweighted
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="joint_loss_weight"):
            endpoint_module(joint_loss_weight=bad)
