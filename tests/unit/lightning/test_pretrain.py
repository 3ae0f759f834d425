"""PretrainModule: teacher-forced loss, PAD handling, null condition, a tiny Trainer run, predict, schedule."""

import math
import os

import lightning as L
import numpy as np
import pytest
import torch
from lightning.pytorch.loggers import CSVLogger

from topogpt.config import ModelConfig
from topogpt.data.examples import example_graphs
from topogpt.data.lane_graph import LaneGraph
from topogpt.data.raster import rasterize_batch
from topogpt.data.tokenizer import LaneTokenizer
from topogpt.lightning import PretrainModule, WarmupCosineLR

pytestmark = pytest.mark.filterwarnings("ignore:.*self.log.*:UserWarning", "ignore:.*does not have many workers.*")

TOKENIZER = dict(max_lanes=12)


def small_graphs() -> list[LaneGraph]:
    return [g for g in example_graphs() if g.num_lanes <= 12][:4]


def make_batch(graphs: list[LaneGraph], null: bool = False) -> dict:
    ids, mask = LaneTokenizer(**TOKENIZER).encode_batch(graphs)
    return {
        "tokens": torch.from_numpy(ids),
        "token_mask": torch.from_numpy(mask),
        "raster": torch.from_numpy(rasterize_batch(graphs)),
        "graph": list(graphs),
        "null_condition": torch.full((len(graphs),), null),
    }


def make_module(**kw) -> PretrainModule:
    return PretrainModule(ModelConfig.from_name("topogpt-debug"), tokenizer=TOKENIZER, **kw)


def test_training_step_decreases_loss():
    module = make_module()
    batch = make_batch(small_graphs())
    opt = torch.optim.AdamW(module.parameters(), lr=3e-3)
    losses = []
    for _ in range(6):
        loss = module.training_step(batch, 0)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[0] == pytest.approx(math.log(module.model_config.vocab_size), rel=0.1)  # ~uniform at init
    assert losses[-1] < losses[0] - 0.5, losses


def test_pad_and_mask_are_ignored():
    module = make_module().eval()
    batch = make_batch(small_graphs())
    loss, _, valid = module._loss(batch)
    assert int(valid.sum()) == int(batch["token_mask"][:, 1:].sum())
    padded = dict(batch)
    padded["tokens"] = torch.nn.functional.pad(batch["tokens"], (0, 7), value=0)
    padded["token_mask"] = torch.nn.functional.pad(batch["token_mask"], (0, 7), value=False)
    assert torch.allclose(module._loss(padded)[0], loss, atol=1e-6)
    # token_mask alone also excludes positions (here: drop each row's last real token from the loss)
    masked = dict(batch)
    m = batch["token_mask"].clone()
    m[torch.arange(len(m)), m.sum(1) - 1] = False
    masked["token_mask"] = m
    _, _, valid2 = module._loss(masked)
    assert int(valid2.sum()) == int(valid.sum()) - len(m)


HEADS = dict(point_grid=(64, 64), point_axis_embedding=True, point_axis_head=True)
SCENE = dict(point_scene_head=True, point_scene_embedding=True, point_scene_dim=8)


@pytest.mark.parametrize("kw", [{}, HEADS, {**HEADS, **SCENE}], ids=["plain", "point-axes", "point-axes+scene"])
def test_loss_scores_only_real_positions_like_a_full_cross_entropy(kw):
    """The head runs on scored positions only; the loss equals the cross-entropy over the full logits."""
    module = PretrainModule(ModelConfig.from_name("topogpt-debug", **kw), tokenizer=TOKENIZER).eval()
    batch = make_batch(small_graphs())
    loss, logits, valid = module._loss(batch)
    full = module(batch["raster"], batch["tokens"][:, :-1], batch["null_condition"])  # (B, T-1, V)
    torch.testing.assert_close(logits, full[valid], atol=1e-5, rtol=1e-5)
    target = batch["tokens"][:, 1:].masked_fill(~valid, -100)
    ref = torch.nn.functional.cross_entropy(full.flatten(0, 1), target.flatten(), ignore_index=-100)
    torch.testing.assert_close(loss, ref, atol=1e-5, rtol=1e-5)


def test_nothing_to_score_gives_a_zero_loss_not_nan():
    module = make_module(point_label_sigma=0.75)
    batch = make_batch(small_graphs())
    batch["token_mask"] = torch.zeros_like(batch["token_mask"])
    for soft in (False, True):
        loss, logits, valid = module._loss(batch, soft=soft)
        assert logits.shape[0] == 0 and not valid.any() and float(loss) == 0.0
        loss.backward()  # still part of the graph


def test_point_targets_spread_over_neighbouring_cells():
    module = make_module(point_label_sigma=0.75)
    tok = module.tokenizer  # 64 x 64 bins: 1.65 m x 1.02 m
    nx = tok.n_bins_x
    inner, corner = 4 + 10 * nx + 5, 4 + 63 * nx + 63
    ids, w = module.point_targets(torch.tensor([2, inner, corner, 3]), 0.75)
    torch.testing.assert_close(w.sum(1), torch.ones(4))
    for row in (0, 3):  # SEP / EOS: one-hot on themselves
        assert w[row].max() == 1.0 and ids[row][w[row].argmax()] == (2 if row == 0 else 3)
    q = ids[1] - 4
    dx, dy = q % nx - 5, q // nx - 10
    assert ids[1][w[1].argmax()] == inner  # the target cell weighs most
    d = torch.sqrt((dx * tok.bin_size[0]) ** 2 + (dy * tok.bin_size[1]) ** 2).float()
    order = torch.argsort(d)
    assert (w[1][order].diff() <= 1e-7).all()  # weights fall with the distance in metres
    assert dx.abs().max() == 1 and dy.abs().max() == 2  # ceil(2 sigma / bin) cells on each axis
    # at the grid's corner, no weight leaves the grid
    qc = ids[2][w[2] > 0] - 4
    assert ((qc % nx) <= 63).all() and ((qc // nx) <= 63).all() and int((w[2] > 0).sum()) < int((w[1] > 0).sum())


def test_soft_point_targets_change_training_loss_not_validation_loss():
    batch = make_batch(small_graphs())
    torch.manual_seed(0)
    hard = make_module().eval()
    torch.manual_seed(0)
    soft = make_module(point_label_sigma=0.75).eval()
    assert torch.allclose(soft._loss(batch)[0], hard._loss(batch)[0])  # validation: one-hot for both
    assert torch.allclose(hard._loss(batch, soft=True)[0], hard._loss(batch)[0])  # sigma 0: one-hot
    assert not torch.allclose(soft._loss(batch, soft=True)[0], soft._loss(batch)[0])
    with pytest.raises(ValueError, match="point_label_sigma"):
        make_module(point_label_sigma=-1.0)


def test_null_condition_ignores_raster():
    module = make_module().eval()
    batch = make_batch(small_graphs(), null=True)
    other = dict(batch, raster=torch.randn_like(batch["raster"]))
    assert torch.allclose(module._loss(batch)[0], module._loss(other)[0])
    cond = make_batch(small_graphs(), null=False)
    assert not torch.allclose(module._loss(cond)[0], module._loss(dict(cond, raster=other["raster"]))[0])


def test_bad_batch_and_mismatched_tokenizer():
    module = make_module()
    with pytest.raises(ValueError, match="'tokens'"):
        module._loss({"raster": torch.zeros(1, 2, 160, 256)})
    with pytest.raises(ValueError, match="vocab_size"):
        PretrainModule(ModelConfig.from_name("topogpt-debug"), tokenizer=dict(n_bins_x=32))
    with pytest.raises(ValueError, match="block_size"):
        PretrainModule(ModelConfig.from_name("topogpt-debug", block_size=50), tokenizer=dict(max_lanes=20))


class _Scenes(torch.utils.data.Dataset):
    def __init__(self, graphs):
        self.graphs = graphs

    def __len__(self):
        return len(self.graphs)

    def __getitem__(self, i):
        return self.graphs[i]


def _loader(graphs, batch_size=2):
    return torch.utils.data.DataLoader(_Scenes(graphs), batch_size=batch_size, collate_fn=make_batch)


def test_fit_validate_predict_and_checkpoint(tmp_path):
    graphs = small_graphs()
    module = make_module(num_eval_samples=2, eval_batch_size=2, num_log_images=2)
    trainer = L.Trainer(
        max_epochs=2,
        accelerator="cpu",
        logger=CSVLogger(tmp_path),
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        limit_val_batches=1,
    )
    trainer.fit(module, _loader(graphs), _loader(graphs))
    metrics = trainer.callback_metrics
    for key in ("train/loss", "val/loss", "val/token_acc", "val/M-P", "val/M-R", "val/M-T", "val/R@1.0"):
        assert key in metrics, sorted(metrics)
    assert 0.0 <= float(metrics["val/token_acc"]) <= 1.0
    assert trainer.global_step == 4
    sched = trainer.lr_scheduler_configs[0].scheduler
    assert isinstance(sched, WarmupCosineLR) and sched.max_steps == 4
    pngs = os.listdir(os.path.join(trainer.log_dir, "samples"))
    assert sorted(pngs) == ["epoch_0000.png", "epoch_0001.png"]
    assert module.last_eval["image"].shape[0] == 2 * 160 and len(module.last_eval["preds"]) == 2

    preds = trainer.predict(module, _loader(graphs[:2]))
    assert len(preds) == 1 and len(preds[0]) == 2 and all(isinstance(g, LaneGraph) for g in preds[0])
    assert all(g.scores is not None and len(g.scores) == g.num_lanes for g in preds[0])

    path = tmp_path / "m.ckpt"
    trainer.save_checkpoint(path)
    ckpt = torch.load(path, weights_only=False)
    assert not any("kv_cache" in k for k in ckpt["state_dict"])
    again = PretrainModule.load_from_checkpoint(path)
    assert again.model_config == module.model_config and again.tokenizer.max_lanes == 12
    for a, b in zip(again.state_dict().values(), module.state_dict().values(), strict=True):
        assert torch.equal(a, b)


def _trainer(tmp_path, epochs):
    return L.Trainer(
        max_epochs=epochs,
        accelerator="cpu",
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        limit_val_batches=0,
    )


def test_resume_continues_steps_and_schedule(tmp_path):
    """1 epoch + resume from its checkpoint == 2 epochs straight: same step count, LR and weights."""
    graphs = small_graphs()
    kw = dict(eval_every_n_epochs=0, scheduler=lambda opt: WarmupCosineLR(opt, warmup_steps=1, max_steps=4))
    torch.manual_seed(0)
    straight = make_module(**kw)
    t = _trainer(tmp_path, 2)
    t.fit(straight, _loader(graphs))
    torch.manual_seed(0)
    first = make_module(**kw)
    t1 = _trainer(tmp_path, 1)
    t1.fit(first, _loader(graphs))
    t1.save_checkpoint(tmp_path / "last.ckpt")
    torch.manual_seed(1)  # different init: the checkpoint must restore everything
    resumed = make_module(**kw)
    t2 = _trainer(tmp_path, 2)
    t2.fit(resumed, _loader(graphs), ckpt_path=tmp_path / "last.ckpt")
    assert t2.global_step == t.global_step == 4
    s2, s = t2.lr_scheduler_configs[0].scheduler, t.lr_scheduler_configs[0].scheduler
    assert s2.max_steps == s.max_steps == 4 and s2.last_epoch == s.last_epoch
    assert s2.get_last_lr() == pytest.approx(s.get_last_lr())
    for a, b in zip(resumed.state_dict().values(), straight.state_dict().values(), strict=True):
        assert torch.allclose(a, b, atol=1e-6)


def test_warmup_cosine_schedule():
    opt = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=1.0)
    s = WarmupCosineLR(opt, warmup_steps=10, max_steps=110, min_lr_ratio=0.1)
    f = np.array([s.factor(i) for i in range(120)])
    assert f[0] == pytest.approx(0.1) and f[9] == pytest.approx(1.0)
    assert np.all(np.diff(f[:10]) > 0) and np.all(np.diff(f[10:111]) < 0)
    assert f[60] == pytest.approx(0.55) and f[110:] == pytest.approx(0.1)
    assert WarmupCosineLR(opt, warmup_steps=2).factor(1000) == 1.0  # no max_steps yet: constant
    # a trainer-derived end survives loading an older state (resume into a longer run)
    old = WarmupCosineLR(opt, warmup_steps=2)
    old.set_max_steps_from_trainer(50)
    new = WarmupCosineLR(opt, warmup_steps=2)
    new.set_max_steps_from_trainer(80)
    new.load_state_dict(old.state_dict())
    assert new.max_steps == 80
    fixed = WarmupCosineLR(opt, warmup_steps=2, max_steps=10)
    fixed.load_state_dict(old.state_dict())
    assert fixed.max_steps == 50  # an explicit schedule is restored as saved


def test_validation_scores_are_the_lane_level_metrics():
    gs = small_graphs()[:2]
    module = make_module()
    perfect = module.score_lanes([g.replace(scores=np.ones(g.num_lanes)) for g in gs], gs)
    assert perfect["M-P"] == perfect["M-R"] == perfect["lane_f1"] == 1.0
    half = [g.subset(np.arange(g.num_lanes) < g.num_lanes // 2) for g in gs]
    r = module.score_lanes(half, gs)
    assert r["M-P"] == 1.0 and r["M-R"] == pytest.approx(sum(h.num_lanes for h in half) / sum(g.num_lanes for g in gs))
    empty = module.score_lanes([LaneGraph.empty()], gs[:1])
    assert empty["M-P"] == 0.0 and empty["M-R"] == 0.0 and empty["lane_f1"] == 0.0


def test_comparison_image_draws_lanes_over_their_raster_at_any_range():
    """Validation images draw the lanes in the raster's own box (the main job's is half the paper's range)."""
    import cv2

    from topogpt.data.raster import Rasterizer
    from topogpt.lightning.pretrain import render_comparison

    box = {"x_range": (-26.0, 26.0), "y_range": (-16.0, 16.0)}
    g = max((e.crop(**box) for e in example_graphs()), key=lambda e: e.num_lanes)
    raster = Rasterizer(**box, width=128, height=80)(g)
    occupied = (np.abs(raster).sum(0) > 0)[::-1]  # (Y, X), y up like the drawings

    def grow(mask):  # within 2 px
        return cv2.dilate(mask.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0

    def agreement(**kw):
        """(share of drawn GT pixels near the raster's, share of raster pixels near the drawing)."""
        gt = render_comparison(raster, g, g, **kw)[:, 129:257, 1] > 0  # the GT panel, green channel
        return (gt & grow(occupied)).sum() / gt.sum(), (occupied & grow(gt)).sum() / occupied.sum()

    assert g.num_lanes >= 3
    assert min(agreement(**box)) > 0.95
    assert agreement()[1] < 0.5  # drawn in the paper's box, the lanes cover a quarter of the picture


def test_validation_images_of_a_half_range_prior_line_up_with_their_raster():
    """The module draws its validation images in its tokenizer's box (checked on the image's own panels)."""
    import cv2

    from topogpt.data.raster import Rasterizer

    box = {"x_range": (-26.0, 26.0), "y_range": (-16.0, 16.0)}
    module = PretrainModule(
        ModelConfig.from_name("topogpt-debug", raster_size=(80, 128)), tokenizer=dict(max_lanes=12, **box)
    ).eval()
    g = max((e.crop(**box) for e in example_graphs()), key=lambda e: e.num_lanes)
    module._eval = [(torch.from_numpy(Rasterizer(**box, width=128, height=80)(g)), g, torch.tensor(False))]
    with pytest.warns(UserWarning):  # self.log without a Trainer
        module.on_validation_epoch_end()
    img = module.last_eval["image"]
    occupied, gt = img[:, :128, 0] > 0, img[:, 129:257, 1] > 0  # raster panel, GT panel (green)
    near = cv2.dilate(gt.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    assert (occupied & near).sum() / occupied.sum() > 0.95


def endpoint_module(tokenizer: dict | None = None, **kw) -> PretrainModule:
    cfg = ModelConfig.from_name("topogpt-debug").replace(point_grid=(64, 64), point_scene_head=True, point_scene_dim=8)
    return PretrainModule(cfg, tokenizer=tokenizer or TOKENIZER, **kw)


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
    logp = module.endpoint_head(cells).log_softmax(dim=1)  # (B, C, 2)
    expected, n = 0.0, 0
    for b, g in enumerate(graphs):
        info = tok.encode_with_info(g)
        assert len(info.order) == g.num_lanes
        lanes = g.lanes[info.order]  # (M, K, 2) in sequence order
        for kind, end in ((0, 0), (1, -1)):
            q, _ = tok.quantize(lanes[:, end])
            expected -= logp[b, torch.from_numpy(tok.points_to_tokens(q) - 4), kind].sum().item()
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
    assert plain.endpoint_head is None and "endpoint_head.weight" not in plain.state_dict()
    batch = make_batch(small_graphs())
    assert torch.allclose(aux.eval()._loss(batch)[0], plain._loss(batch)[0])  # val/loss: tokens only
    extra = {}
    token_loss = aux.train()._loss(batch, soft=True, extra=extra)[0]
    total = aux.training_step(batch, 0)
    assert total.item() == pytest.approx(token_loss.item() + 0.5 * extra["endpoint"].item(), rel=1e-5)
    opt = torch.optim.AdamW(aux.parameters(), lr=3e-3)
    first = extra["endpoint"].item()
    for _ in range(8):
        opt.zero_grad()
        aux.training_step(batch, 0).backward()
        opt.step()
    extra = {}
    aux._loss(batch, soft=True, extra=extra)
    assert extra["endpoint"].item() < first - 0.5, (first, extra["endpoint"].item())
    assert aux.encoder.cnn[0].conv1.weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="point_scene_head"):
        make_module(endpoint_loss_weight=1.0)
    with pytest.raises(ValueError, match="endpoint_loss_weight"):
        endpoint_module(endpoint_loss_weight=-1.0)
