"""Behaviour across the restructure: checkpoints and seeds of the code before it give the same numbers now.

The fixtures in tests/fixtures/legacy/ were made by the code of commit 0461e14 (see the README there): a small
model of the CPU main job's family (point heads, endpoint loss, ends-first tokens, half-range BEV box) trained
400 steps on the CARLA towns, 16 held-out Town10HD scenes, what that code computed on them, and the logits of
the TopoGPT-S preset at random init and seed 0.
"""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from topogpt import checkpoints as legacy
from topogpt.data.batches.pipeline import SampleBuilder
from topogpt.data.scene.examples import example_graphs
from topogpt.data.scene.lane_graph import LaneGraph
from topogpt.generate import generate
from topogpt.lightning import PretrainModule
from topogpt.lightning.base import param_groups
from topogpt.models import ALSTWithPointHeads

FIXTURES = Path(__file__).resolve().parents[2] / "fixtures" / "legacy"
CKPT = FIXTURES / "main_job_small.ckpt"
ROOT = Path(__file__).resolve().parents[3]


def held_out_scenes() -> list[LaneGraph]:
    z = np.load(FIXTURES / "town10hd_scenes.npz")
    lanes, edges = (
        np.split(z["lanes"], np.cumsum(z["lane_counts"])[:-1]),
        np.split(z["edges"], np.cumsum(z["edge_counts"])[:-1]),
    )
    return [LaneGraph(lane, e, name=str(n)) for lane, e, n in zip(lanes, edges, z["names"], strict=True)]


def tensors(batch: dict) -> dict:
    return {k: torch.from_numpy(batch[k]) for k in ("tokens", "token_mask", "raster", "null_condition")}


def test_a_checkpoint_of_the_old_code_gives_the_same_loss_and_greedy_decodes():
    expected = json.loads((FIXTURES / "main_job_small_expected.json").read_text())
    module = PretrainModule.load_from_checkpoint(CKPT, map_location="cpu").float().eval()
    assert isinstance(module.alst, ALSTWithPointHeads) and module.endpoint_loss is not None
    assert sum(p.numel() for p in module.parameters()) == expected["parameters"]
    assert module.bev.x_range == (-26.0, 26.0) and module.bev.n_bins_x == 32 and module.bev.raster_size == (80, 128)
    scenes = held_out_scenes()
    batch = tensors(SampleBuilder(module.tokenizer)(scenes, np.random.default_rng(0)))
    with torch.no_grad():
        out = module.losses(batch)
        acc = float((out["logits"].argmax(-1) == batch["tokens"][:, 1:][out["valid"]]).float().mean())
        prefix, grid = module.encoder(batch["raster"], batch["null_condition"])
        res = generate(module.alst, prefix, grid, module.tokenizer, constraints=module.decode_constraints)
    assert float(out["loss"]) == pytest.approx(expected["val_loss"], abs=1e-5)
    assert acc == pytest.approx(expected["token_acc"], abs=1e-6)
    assert res.ids.tolist() == expected["greedy_ids"]
    assert [g.num_lanes for g in res.graphs] == expected["lanes_per_scene"]


def test_the_S_preset_at_seed_0_gives_the_same_logits():
    ref = np.load(FIXTURES / "S_seed0_logits.npz")
    torch.manual_seed(0)
    module = PretrainModule("topogpt-s").eval()
    assert sum(p.numel() for p in module.parameters()) == int(ref["parameters"])
    batch = SampleBuilder(module.tokenizer)([example_graphs()[0], example_graphs()[8]], np.random.default_rng(0))
    np.testing.assert_array_equal(batch["tokens"], ref["tokens"])
    assert float(np.abs(batch["raster"]).sum()) == pytest.approx(float(ref["raster_sum"]), rel=1e-6)
    with torch.no_grad():
        logits = module(torch.from_numpy(batch["raster"]), torch.from_numpy(batch["tokens"])[:, :-1]).float()
    np.testing.assert_allclose(logits[tuple(torch.from_numpy(ref["index"]))].numpy(), ref["values"], atol=1e-5)
    np.testing.assert_allclose(logits.logsumexp(-1).numpy(), ref["logsumexp"], atol=1e-5)


def test_the_main_job_config_builds_the_same_model():
    from topogpt.cli import cli_main

    expected = json.loads((FIXTURES / "main_job_small_expected.json").read_text())
    configs = ["configs/pretrain/base.yaml", "configs/pretrain/carla_tiny.yaml"]
    cli = cli_main([a for c in configs for a in ("--config", str(ROOT / c))], run=False)
    assert sum(p.numel() for p in cli.model.parameters()) == expected["main_job_parameters"]


def test_resuming_an_old_checkpoint_maps_its_names_and_optimizer_states():
    old = torch.load(CKPT, map_location="cpu", weights_only=False)
    old_state = old["optimizer_states"][0]["state"]
    old_names = list(old["state_dict"])
    ckpt = torch.load(CKPT, map_location="cpu", weights_only=False)
    hp = legacy.upgrade_hparams(ckpt["hyper_parameters"])
    hp = {k: v for k, v in hp.items() if not k.startswith("_")}
    module = PretrainModule(**hp)  # what the run's YAML builds today
    module.on_load_checkpoint(ckpt)  # Lightning's resume calls this before loading state and optimizer
    module.load_state_dict(ckpt["state_dict"])  # strict: every name maps
    optimizer = module.configure_optimizers()["optimizer"]
    optimizer.load_state_dict(ckpt["optimizer_states"][0])
    by_id = {id(p): n for n, p in module.named_parameters()}
    renamed = list(legacy.rename_state(dict.fromkeys(old_names)))
    old_index = {
        n: i
        for i, n in enumerate(
            n
            for g in param_groups([(n, old["state_dict"][o].ndim) for n, o in zip(renamed, old_names, strict=True)])
            for n in g
        )
    }
    for group in optimizer.param_groups:
        for p in group["params"]:
            name = by_id[id(p)]
            state = optimizer.state[p]
            assert state["exp_avg"].shape == p.shape, name
            torch.testing.assert_close(state["exp_avg"], old_state[old_index[name]]["exp_avg"])
    assert (
        old["optimizer_states"][0]["param_groups"][1]["weight_decay"]
        == 0.0
        == optimizer.param_groups[1]["weight_decay"]
    )


def test_removed_options_refuse_the_checkpoint_by_name():
    ckpt = torch.load(CKPT, map_location="cpu", weights_only=False)
    for key, value, match in (
        ("encoder_coords", True, "encoder_coords"),
        ("point_axis_head", False, "point heads"),
    ):
        hp = {**ckpt["hyper_parameters"], "config": {**ckpt["hyper_parameters"]["config"], key: value}}
        with pytest.raises(ValueError, match=match):
            legacy.upgrade_hparams(hp, "old.ckpt")
    with pytest.raises(ValueError, match="label_smoothing"):
        legacy.upgrade_hparams({**ckpt["hyper_parameters"], "label_smoothing": 0.1}, "old.ckpt")


def test_the_point_heads_variant_at_seed_0_gives_the_same_logits_and_endpoint_loss():
    """The CPU main job's model family starts from the same weights for a seed as before the restructure."""
    ref = np.load(FIXTURES / "point_heads_seed0_logits.npz")
    torch.manual_seed(0)
    module = PretrainModule(
        "topogpt-debug",
        point_heads={"pointer_dim": 8},
        tokenizer=dict(max_lanes=60, point_order="ends_first"),
        endpoint_loss_weight=0.5,
        point_label_sigma=0.75,
    ).eval()
    assert sum(p.numel() for p in module.parameters()) == int(ref["parameters"])
    batch = SampleBuilder(module.tokenizer)([example_graphs()[0], example_graphs()[8]], np.random.default_rng(0))
    np.testing.assert_array_equal(batch["tokens"], ref["tokens"])
    tokens, raster = torch.from_numpy(batch["tokens"]), torch.from_numpy(batch["raster"])
    with torch.no_grad():
        logits = module(raster, tokens[:, :-1]).float()
        prefix, grid = module.encoder(raster)
        endpoint = module.endpoint_loss(module.alst.condition(prefix, grid), tokens)
    np.testing.assert_allclose(logits[tuple(torch.from_numpy(ref["index"]))].numpy(), ref["values"], atol=1e-5)
    np.testing.assert_allclose(logits.logsumexp(-1).numpy(), ref["logsumexp"], atol=1e-5)
    assert float(endpoint) == pytest.approx(float(ref["endpoint_loss"]), abs=1e-5)
