"""FinetuneModule: the handoff from a PretrainModule checkpoint (weights copied, fields checked), what each scheme
trains, the flow adapter's identity path, deterministic inference with z, and clear errors on wrong batches."""

from __future__ import annotations

from dataclasses import asdict, replace

import numpy as np
import pytest
import torch

from topogpt.checkpoints import CheckpointError
from topogpt.data.batches.datamodule import LaneGraphDataModule
from topogpt.data.cameras.render import RenderConfig
from topogpt.data.cameras.sensors import SensorConfig
from topogpt.data.scene.bev import PAPER_BEV
from topogpt.lightning import PretrainModule
from topogpt.lightning.finetune import FinetuneModule

BEV = replace(PAPER_BEV, raster_size=(32, 64), n_bins_x=32, n_bins_y=32)  # carla_small's box, a small raster
TOKENIZER = {"max_lanes": 30}
SMALL = dict(
    bev_encoder={"depth": 18, "channels": 16, "z_range": (-1.5, 1.0), "z_bins": 2},
    adapter={"depth": 1, "heads": 2, "steps": 2},
    lora={"rank": 2, "alpha": 4.0},
    num_eval_samples=2,
    eval_batch_size=2,
    num_log_images=1,
)


@pytest.fixture(scope="module")
def pretrained(tmp_path_factory):
    """A PretrainModule checkpoint as Lightning writes it (state_dict + hyper_parameters)."""
    torch.manual_seed(0)
    m = PretrainModule(preset="topogpt-debug", bev=BEV, tokenizer=TOKENIZER)
    path = tmp_path_factory.mktemp("pretrained") / "last.ckpt"
    torch.save({"state_dict": m.state_dict(), "hyper_parameters": dict(m.hparams)}, path)
    return path, m.state_dict()


@pytest.fixture(scope="module")
def batch(carla_small):
    """One validation batch of carla_small at the test box with subset B's cameras at 1/32 (no degradation)."""
    dm = LaneGraphDataModule(
        data_dir=str(carla_small), train_split="train", batch_size=2, num_workers=0, bev=BEV, tokenizer=TOKENIZER,
        degradation=None, sensors=SensorConfig(rig="openlanev2_B", scale=1 / 32, render=RenderConfig(vehicles=(0, 0))),
    )  # fmt: skip
    dm.setup("fit")
    return next(iter(dm.val_dataloader()))


def make(pretrained, **kw) -> FinetuneModule:
    torch.manual_seed(1)
    return FinetuneModule(pretrained=str(pretrained[0]), bev=BEV, tokenizer=TOKENIZER, **{**SMALL, **kw})


def train_steps(m: FinetuneModule, batch, n: int = 2) -> None:
    opt = m.configure_optimizers()["optimizer"]
    m.train()
    for _ in range(n):
        opt.zero_grad()
        m.losses(batch, train=True)["loss"].backward()
        opt.step()


def snapshot(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def test_the_copied_weights_equal_the_checkpoints_at_step_0(pretrained):
    _, state = pretrained
    m = make(pretrained, scheme="full")
    for prefix, part in (("encoder.", m.encoder), ("alst.", m.alst)):
        mine = part.state_dict()
        theirs = {k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)}
        assert sorted(mine) == sorted(theirs)
        assert all(torch.equal(mine[k], theirs[k]) for k in mine)
    lora = make(pretrained, scheme="lora")  # LoRA's B starts at zero: the adapted ALST is the pre-trained one
    tokens = torch.randint(0, 40, (2, 11))
    prefix = torch.randn(2, m.model_config.n_scene_tokens, m.model_config.n_embd)
    grid = m.model_config.scene_grid
    assert torch.allclose(lora.alst(prefix, tokens, grid), m.alst(prefix, tokens, grid), atol=1e-6)


def test_lora_trains_only_the_adapters_the_bev_encoder_and_the_flow_adapter(pretrained, batch):
    m = make(pretrained, scheme="lora")
    with torch.no_grad():  # a non-zero velocity field, so the unrolled steps carry gradients to every DiT layer
        for p in m.adapter.parameters():
            p.add_(0.01 * torch.randn_like(p))
    before = {name: snapshot(getattr(m, name)) for name in ("encoder", "alst", "bev_encoder", "adapter")}
    train_steps(m, batch)
    assert all(torch.equal(v, before["encoder"][k]) for k, v in m.encoder.state_dict().items())
    changed = {k for k, v in m.alst.state_dict().items() if not torch.equal(v, before["alst"][k])}
    assert changed and all("lora_" in k for k in changed)
    assert any("lora_B" in k for k in changed)
    for name in ("bev_encoder", "adapter"):
        part = getattr(m, name)
        moved = [k for k, v in part.state_dict().items() if not torch.equal(v, before[name][k])]
        assert len(moved) > len(before[name]) // 2, name


@pytest.mark.parametrize("scheme", ["freeze", "full", "scratch"])
def test_what_each_scheme_trains(pretrained, batch, scheme):
    _, state = pretrained
    m = make(pretrained, scheme=scheme)
    alst0 = snapshot(m.alst)
    if scheme == "scratch":  # not the pre-trained weights, and no flow target
        assert not torch.equal(alst0["wte.weight"], state["alst.wte.weight"])
        assert not m.has_target
        assert "align" not in m.losses(batch, train=True)
    train_steps(m, batch)
    same = all(torch.equal(v, alst0[k]) for k, v in m.alst.state_dict().items())
    assert same == (scheme == "freeze")


def test_a_mismatched_box_tokenizer_or_model_field_is_named(pretrained):
    path = str(pretrained[0])
    other = replace(BEV, x_range=(-30.0, 30.0))
    with pytest.raises(CheckpointError, match=r"bev\.x_range: checkpoint \[.+\], command line \[-30\.0, 30\.0\]"):
        FinetuneModule(pretrained=path, bev=other, tokenizer=TOKENIZER, **SMALL)
    with pytest.raises(CheckpointError, match=r"tokenizer\.max_lanes: checkpoint 30, command line 20"):
        FinetuneModule(pretrained=path, bev=BEV, tokenizer={"max_lanes": 20}, **SMALL)
    with pytest.raises(CheckpointError, match=r"config\.n_embd: checkpoint 32, command line 64"):
        FinetuneModule(pretrained=path, bev=BEV, tokenizer=TOKENIZER, config={"n_embd": 64}, **SMALL)


def test_a_checkpoint_that_is_not_a_pretrain_module_is_refused(tmp_path):
    path = tmp_path / "other.ckpt"
    torch.save({"state_dict": {"w": torch.zeros(2)}, "hyper_parameters": {"lr": 1.0}}, path)
    with pytest.raises(CheckpointError, match="not a PretrainModule checkpoint"):
        FinetuneModule(pretrained=str(path), bev=BEV, tokenizer=TOKENIZER, **SMALL)
    fine = tmp_path / "finetuned.ckpt"
    torch.save({"state_dict": {"alst.w": torch.zeros(2)}, "hyper_parameters": {"scheme": "lora", "adapter": {},
                "config": {}, "bev": {}, "tokenizer": {}}}, fine)  # fmt: skip
    with pytest.raises(CheckpointError, match="a FinetuneModule checkpoint, not a PretrainModule one"):
        FinetuneModule(pretrained=str(fine), bev=BEV, tokenizer=TOKENIZER, **SMALL)
    with pytest.raises(CheckpointError, match="no such checkpoint file"):
        FinetuneModule(pretrained=str(tmp_path / "missing.ckpt"), bev=BEV, tokenizer=TOKENIZER, **SMALL)
    # without a checkpoint the module is only an architecture (what a fine-tuning checkpoint's weights load into):
    # a fit from it is refused before the first step
    bare = FinetuneModule(preset="topogpt-debug", bev=BEV, tokenizer=TOKENIZER, **SMALL)
    with pytest.raises(ValueError, match="fine-tunes a pre-trained ALST: set --model.init_args.pretrained"):
        bare.on_fit_start()
    bare.on_load_checkpoint({})  # ... unless a fine-tuning checkpoint was restored into it
    bare.on_fit_start()
    FinetuneModule(scheme="scratch", preset="topogpt-debug", bev=BEV, tokenizer=TOKENIZER, **SMALL).on_fit_start()
    with pytest.raises(ValueError, match="lane_weight must be > 0"):
        FinetuneModule(scheme="scratch", preset="topogpt-debug", bev=BEV, tokenizer=TOKENIZER, lane_weight=0.0, **SMALL)
    with pytest.raises(ValueError, match="all 0: nothing trains"):
        FinetuneModule(preset="topogpt-debug", bev=BEV, tokenizer=TOKENIZER, lane_weight=0.0, flow_weight=0.0,
                       align_weight=0.0, **SMALL)  # fmt: skip


def test_batches_without_cameras_are_refused_and_the_condition_is_never_read(pretrained, batch):
    m = make(pretrained)
    with pytest.raises(ValueError, match=r"lacks camera field\(s\) \['images'.*sensors"):
        m.losses({k: v for k, v in batch.items() if k not in ("images", "intrinsics", "cam_to_ego")})
    # a pre-training batch's degraded condition and null flags do not reach the flow target: `raster` alone does
    torch.manual_seed(3)
    clean = m.losses(batch)
    degraded = {**batch, "condition": torch.zeros_like(batch["raster"])}
    degraded["null_condition"] = torch.ones(2, dtype=torch.bool)
    torch.manual_seed(3)
    out = m.losses(degraded)
    for key in ("align", "flow", "lane", "loss"):
        assert torch.equal(out[key], clean[key]), key
    torch.manual_seed(3)
    assert not torch.equal(m.losses({**batch, "raster": torch.zeros_like(batch["raster"])})["align"], clean["align"])


def test_zero_flow_steps_use_the_dits_output_as_the_bev_tokens(pretrained, batch):
    """Table 4's "w/o flow" / Table 5's N_flow = 0: X_bev is the DiT's output on the BEV tokens; no L_flow."""
    m = make(pretrained, adapter={"depth": 1, "heads": 2, "steps": 0})
    with torch.no_grad():
        for p in m.adapter.parameters():
            p.add_(torch.randn_like(p))
        x0, _ = m.bev_tokens(batch)
        assert torch.equal(m.adapter(x0), m.adapter.velocity(x0, torch.zeros(2)))
        assert not torch.allclose(m.adapter(x0), x0)
    out = m.losses(batch, train=True)
    assert "flow" not in out and {"align", "lane"} <= set(out) and torch.isfinite(out["loss"])


def test_inference_is_deterministic_and_lifts_lanes_to_3d(pretrained, batch):
    m = make(pretrained, height={"mode": "constant", "value": -0.33})
    a = m.predict_step(batch, 0)
    b = m.predict_step(batch, 0)
    assert [g.name for g in a] == batch["scene_id"]
    for ga, gb in zip(a, b, strict=True):
        assert np.array_equal(ga.lanes, gb.lanes) and np.array_equal(ga.edges, gb.edges)
        assert np.array_equal(ga.scores, gb.scores)
        assert ga.z is not None and np.all(ga.z == np.float32(-0.33))


def test_the_height_head_learns_from_gt_z(pretrained, batch):
    m = make(pretrained, height={"mode": "head", "value": 0.0})
    graphs = [g.replace(z=np.full(g.lanes.shape[:2], 0.5, np.float32)) for g in batch["graph"]]
    b = {**batch, "graph": graphs}
    first = float(m.losses(b, train=True)["height"])
    assert first == pytest.approx(0.5)  # zero-initialised head: z = value everywhere
    opt = torch.optim.Adam(m.height_head.parameters(), lr=0.05)
    for _ in range(20):
        opt.zero_grad()
        m.losses(b, train=True)["height"].backward()
        opt.step()
    assert float(m.losses(b, train=True)["height"]) < first / 2
    g = m.predict_step(b, 0)[0]
    assert g.z is not None and g.z.shape == g.lanes.shape[:2]


def test_hparams_hold_the_resolved_model_for_resume(pretrained):
    m = make(pretrained)
    h = m.hparams
    assert h.config["n_embd"] == 32 and h.bev == asdict(BEV) and h.tokenizer["max_lanes"] == 30
    assert h.adapter["steps"] == 2 and h.lora["rank"] == 2 and h.bev_encoder["depth"] == 18


# ------------------------------------------------------------------ the rows of Tables 3-5
#: row -> (the losses it computes, the parts that receive gradients); "lora" = ALST's LoRA weights, "alst" = the rest
ROWS = {
    "schemes:scratch": ({"lane"}, {"bev_encoder", "adapter", "alst"}),
    "schemes:freeze": ({"flow", "align", "lane"}, {"bev_encoder", "adapter"}),
    "schemes:lora": ({"flow", "align", "lane"}, {"bev_encoder", "adapter", "lora"}),
    "schemes:full": ({"flow", "align", "lane"}, {"bev_encoder", "adapter", "alst"}),
    "losses:no_flow": ({"align", "lane"}, {"bev_encoder", "adapter", "lora"}),  # w/o flow: the DiT, no L_flow
    "losses:align_only": ({"flow", "align"}, {"bev_encoder", "adapter"}),  # w/ flow, L_align only: no LoRA
    "losses:lane_only": ({"flow", "lane"}, {"bev_encoder", "adapter", "lora"}),  # w/ flow, L_lane only
    "losses:full": ({"flow", "align", "lane"}, {"bev_encoder", "adapter", "lora"}),
    **{f"steps:{n}": ({"align", "lane"} if n == 0 else {"flow", "align", "lane"}, {"bev_encoder", "adapter", "lora"})
       for n in (0, 3, 6, 9)},
}  # fmt: skip


def _row_settings(row: str) -> dict:
    """The FinetuneModule settings of a row, read from the shipped OpenLane-V2 sweep and loss fragment."""
    import yaml

    from tests.rehearsal.runs import ROOT
    from topogpt.tools.sweep import grid, load_sweep

    table, value = row.split(":")
    for args in grid(load_sweep(ROOT / f"configs/sweeps/openlanev2_A_{table}.yaml")):
        key, _, got = args[-1].removeprefix("--").partition("=")
        if key == "config" and got.endswith(f"/{value}.yaml"):
            return yaml.safe_load((ROOT / got).read_text())["model"]["init_args"]
        if key == "model.init_args.scheme" and got == value:
            return {"scheme": value}
        if key == "model.init_args.adapter.steps" and got == value:
            return {"adapter": {"steps": int(value)}}
    raise AssertionError(f"no point {row} in the OpenLane-V2 sweeps")


@pytest.mark.parametrize("row", list(ROWS))
def test_each_table_row_computes_its_losses_and_trains_its_parts(pretrained, batch, row):
    losses, parts = ROWS[row]
    kw = _row_settings(row)
    kw["adapter"] = {**SMALL["adapter"], **kw.get("adapter", {})}
    m = make(pretrained, **kw)
    m.train()
    out = m.losses(batch, train=True)
    assert {k for k in ("flow", "align", "lane") if k in out} == losses
    out["loss"].backward()

    def part(name: str) -> str:
        top = name.split(".")[0]
        return ("lora" if "lora_" in name else "alst") if top == "alst" else top

    trainable = {n: p for n, p in m.named_parameters() if p.requires_grad}
    assert {part(n) for n in trainable} == parts
    unused = [n for n, p in trainable.items() if p.grad is None]
    assert not unused, unused[:5]  # DDP's default strategy refuses a trainable parameter without a gradient
    assert all(p.grad is None for n, p in m.named_parameters() if not p.requires_grad)
