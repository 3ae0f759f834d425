"""PretrainModule: teacher-forced loss, PAD handling, null condition, a tiny Trainer run, predict, resume, metrics."""

import math
import os

import lightning as L
import numpy as np
import pytest
import torch
from lightning.pytorch.loggers import CSVLogger

from topogpt.data.scene.bev import BEVGrid
from topogpt.data.scene.examples import example_graphs
from topogpt.data.scene.lane_graph import LaneGraph
from topogpt.data.scene.raster import Rasterizer, rasterize_batch
from topogpt.data.scene.tokenizer import LaneTokenizer
from topogpt.lightning import PretrainModule, WarmupCosineLR
from topogpt.models import ALST, ALSTWithPointHeads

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
    return PretrainModule("topogpt-debug", tokenizer=TOKENIZER, **kw)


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
    out = module.losses(batch)
    loss, valid = out["loss"], out["valid"]
    assert int(valid.sum()) == int(batch["token_mask"][:, 1:].sum())
    padded = dict(batch)
    padded["tokens"] = torch.nn.functional.pad(batch["tokens"], (0, 7), value=0)
    padded["token_mask"] = torch.nn.functional.pad(batch["token_mask"], (0, 7), value=False)
    assert torch.allclose(module.losses(padded)["loss"], loss, atol=1e-6)
    # token_mask alone also excludes positions (here: drop each row's last real token from the loss)
    masked = dict(batch)
    m = batch["token_mask"].clone()
    m[torch.arange(len(m)), m.sum(1) - 1] = False
    masked["token_mask"] = m
    valid2 = module.losses(masked)["valid"]
    assert int(valid2.sum()) == int(valid.sum()) - len(m)


@pytest.mark.parametrize("heads", [None, {"pointer_dim": 8}], ids=["paper", "point-heads"])
def test_loss_scores_only_real_positions_like_a_full_cross_entropy(heads):
    """The head runs on scored positions only; the loss equals the cross-entropy over the full logits."""
    module = make_module(point_heads=heads).eval()
    assert type(module.alst) is (ALST if heads is None else ALSTWithPointHeads)
    batch = make_batch(small_graphs())
    out = module.losses(batch)
    loss, logits, valid = out["loss"], out["logits"], out["valid"]
    full = module(batch["raster"], batch["tokens"][:, :-1], batch["null_condition"])  # (B, T-1, V)
    torch.testing.assert_close(logits, full[valid], atol=1e-5, rtol=1e-5)
    target = batch["tokens"][:, 1:].masked_fill(~valid, -100)
    ref = torch.nn.functional.cross_entropy(full.flatten(0, 1), target.flatten(), ignore_index=-100)
    torch.testing.assert_close(loss, ref, atol=1e-5, rtol=1e-5)


def test_nothing_to_score_gives_a_zero_loss_not_nan():
    module = make_module(point_label_sigma=0.75)
    batch = make_batch(small_graphs())
    batch["token_mask"] = torch.zeros_like(batch["token_mask"])
    for train in (False, True):
        out = module.losses(batch, train=train)
        loss, logits, valid = out["loss"], out["logits"], out["valid"]
        assert logits.shape[0] == 0 and not valid.any() and float(loss) == 0.0
        loss.backward()  # still part of the graph


def test_soft_point_targets_change_training_loss_not_validation_loss():
    batch = make_batch(small_graphs())
    torch.manual_seed(0)
    hard = make_module().eval()
    torch.manual_seed(0)
    soft = make_module(point_label_sigma=0.75).eval()

    def loss(m, train=False):
        return m.losses(batch, train=train)["loss"]

    assert torch.allclose(loss(soft), loss(hard))  # validation: one-hot for both
    assert torch.allclose(loss(hard, train=True), loss(hard))  # sigma 0: one-hot
    assert not torch.allclose(loss(soft, train=True), loss(soft))
    with pytest.raises(ValueError, match="point_label_sigma"):
        make_module(point_label_sigma=-1.0)


def test_null_condition_ignores_raster():
    module = make_module().eval()
    batch = make_batch(small_graphs(), null=True)
    other = dict(batch, raster=torch.randn_like(batch["raster"]))
    assert torch.allclose(module.losses(batch)["loss"], module.losses(other)["loss"])
    cond = make_batch(small_graphs(), null=False)
    assert not torch.allclose(module.losses(cond)["loss"], module.losses(dict(cond, raster=other["raster"]))["loss"])


def test_bad_batch_and_a_model_config_that_contradicts_the_data():
    module = make_module()
    with pytest.raises(ValueError, match="'tokens'"):
        module.losses({"raster": torch.zeros(1, 2, 160, 256)})
    with pytest.raises(ValueError, match="unknown model preset"):
        PretrainModule("topogpt-xl")
    with pytest.raises(ValueError, match="unknown field"):
        PretrainModule("topogpt-debug", {"n_layers": 3})
    # vocabulary, sequence length and raster size follow the BEV grid and the tokenizer ...
    m = PretrainModule("topogpt-debug", bev=BEVGrid(n_bins_x=32, raster_size=(80, 128)), tokenizer=dict(max_lanes=20))
    assert (m.model_config.vocab_size, m.model_config.block_size) == (4 + 32 * 64, 2 + 5 * 20)
    assert m.model_config.raster_size == (80, 128) and m.model_config.scene_grid == (5, 8)
    # ... and a whole ModelConfig that says otherwise is refused by field
    from topogpt.config import ModelConfig

    with pytest.raises(ValueError, match="vocab_size"):
        PretrainModule("topogpt-debug", ModelConfig.from_name("topogpt-debug"), bev=BEVGrid(n_bins_x=32))
    with pytest.raises(ValueError, match="block_size"):
        PretrainModule("topogpt-debug", ModelConfig.from_name("topogpt-debug", block_size=50), tokenizer=TOKENIZER)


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
    assert again.model_config == module.model_config and again.tokenizer.max_lanes == 12 and again.bev == module.bev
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


def test_validation_images_of_a_half_range_prior_line_up_with_their_raster():
    """The module draws its validation images in its tokenizer's box (checked on the image's own panels)."""
    import cv2

    bev = BEVGrid(x_range=(-26.0, 26.0), y_range=(-16.0, 16.0), raster_size=(80, 128))
    module = PretrainModule("topogpt-debug", bev=bev, tokenizer=dict(max_lanes=12)).eval()
    g = max((e.crop(bev.x_range, bev.y_range) for e in example_graphs()), key=lambda e: e.num_lanes)
    module._eval = [(torch.from_numpy(Rasterizer(bev)(g)), g, torch.tensor(False))]
    with pytest.warns(UserWarning):  # self.log without a Trainer
        module.on_validation_epoch_end()
    img = module.last_eval["image"]
    occupied, gt = img[:, :128, 0] > 0, img[:, 129:257, 1] > 0  # raster panel, GT panel (green)
    near = cv2.dilate(gt.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    assert (occupied & near).sum() / occupied.sum() > 0.95


def test_validation_scores_are_the_lane_level_metrics_of_the_decoded_subset():
    """on_validation_epoch_end scores the decoded subset with its LaneLevelMetrics instance (reset after)."""
    gs = small_graphs()[:2]
    module = make_module().eval()
    module._eval = [(torch.from_numpy(rasterize_batch([g])[0]), g, torch.tensor(False)) for g in gs]
    module.generate_graphs = lambda raster, null: [g.subset(np.arange(g.num_lanes) < g.num_lanes // 2) for g in gs]
    with pytest.warns(UserWarning):  # self.log without a Trainer
        module.on_validation_epoch_end()
    scores = module.last_eval["scores"]
    half = sum(g.num_lanes // 2 for g in gs) / sum(g.num_lanes for g in gs)
    assert scores["M-P"] == 1.0 and scores["M-R"] == pytest.approx(half)
    assert scores["lane_f1"] == pytest.approx(2 * half / (1 + half))
    assert module.val_lanes.sizes == []  # reset for the next validation


def test_the_hugging_face_layout_round_trips(tmp_path):
    """save_pretrained writes config.json + model.safetensors; from_pretrained rebuilds the same model offline."""
    import json

    from topogpt.models.point_heads import PointHeadsConfig

    torch.manual_seed(0)
    heads = PointHeadsConfig(pointer_dim=8)
    module = PretrainModule(preset="topogpt-debug", point_heads=heads, endpoint_loss_weight=0.5)
    module.save_pretrained(tmp_path / "hub")
    config = json.loads((tmp_path / "hub" / "config.json").read_text())
    assert config["_class_path"] == "topogpt.lightning.pretrain.PretrainModule" and config["preset"] == "topogpt-debug"
    loaded = PretrainModule.from_pretrained(tmp_path / "hub")
    mine, theirs = module.state_dict(), loaded.state_dict()
    assert mine.keys() == theirs.keys() and all(torch.equal(mine[k], theirs[k]) for k in mine)
    assert loaded.hparams.point_heads == module.hparams.point_heads and loaded.bev == module.bev
