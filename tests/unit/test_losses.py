"""topogpt.losses: Gaussian point targets, the token loss and the endpoint loss (trained through a PretrainModule)."""

import pytest
import torch

from topogpt.data.scene.bev import PAPER_BEV
from topogpt.data.scene.examples import example_graphs
from topogpt.data.scene.lane_graph import LaneGraph
from topogpt.data.scene.raster import rasterize_batch
from topogpt.data.scene.tokenizer import LaneTokenizer
from topogpt.lightning import PretrainModule
from topogpt.losses import point_targets, token_loss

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
