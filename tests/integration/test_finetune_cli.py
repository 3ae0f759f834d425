"""The handoff through the CLI, on real (small) CARLA shards: a tiny pre-training fit -> its checkpoint -> a tiny
fine-tuning fit from it (frozen parts unchanged, resumable), then `predict` on frames in the OpenLane-V2 layout
-> a submission that `topogpt.evaluate` and the devkit score alike; the fine-tuned checkpoint loads, validates,
predicts and resumes with the pre-training file deleted, and round-trips through the Hugging Face layout."""

from __future__ import annotations

import pickle
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from topogpt.cli import cli_main
from topogpt.data.cameras.render import RenderConfig
from topogpt.data.openlanev2.export import ExportConfig, export
from topogpt.data.scene.bev import PAPER_BEV

ROOT = Path(__file__).resolve().parents[2]
PRE = [str(ROOT / "configs/pretrain/base.yaml"), str(ROOT / "configs/debug/tiny.yaml")]
FT = [str(ROOT / "configs/finetune/base.yaml"), str(ROOT / "configs/debug/finetune_tiny.yaml")]


def _configs(files):
    return [a for f in files for a in ("--config", f)]


def _fit(files, data_dir, out, steps, extra=()):
    return cli_main(
        [
            "fit",
            *_configs(files),
            f"--data.init_args.data_dir={data_dir}",
            "--data.init_args.prepare_config=null",
            "--trainer.fast_dev_run=false",
            f"--trainer.max_steps={steps}",
            "--trainer.limit_val_batches=1",
            f"--trainer.val_check_interval={steps}",
            "--trainer.check_val_every_n_epoch=null",
            f"--trainer.default_root_dir={out}",
            "--trainer.callbacks+=lightning.pytorch.callbacks.ModelCheckpoint",
            f"--trainer.callbacks.dirpath={out}/ckpt",
            "--trainer.callbacks.save_last=true",
            "--seed_everything=0",
            *extra,
        ]
    )


@pytest.fixture(scope="module")
def pretrained(carla_small, tmp_path_factory):
    out = tmp_path_factory.mktemp("pretrain")
    _fit(PRE, carla_small, out, 2)
    return out / "ckpt" / "last.ckpt"


@pytest.fixture(scope="module")
def finetuned(carla_small, pretrained, tmp_path_factory):
    out = tmp_path_factory.mktemp("finetune")
    cli = _fit(FT, carla_small, out, 2, [f"--model.init_args.pretrained={pretrained}"])
    return out, cli


def test_finetuning_from_a_pretraining_checkpoint_keeps_the_frozen_parts(pretrained, finetuned):
    out, cli = finetuned
    assert cli.trainer.global_step == 2
    pre = torch.load(pretrained, map_location="cpu", weights_only=True)["state_dict"]
    ft = torch.load(out / "ckpt" / "last.ckpt", map_location="cpu", weights_only=True)["state_dict"]
    frozen = [k for k in pre if k.startswith("encoder.")]
    assert frozen and all(torch.equal(pre[k], ft[k]) for k in frozen)
    for k, v in pre.items():  # ALST's base weights, under peft's base_layer where LoRA wraps a linear
        if k.startswith("alst."):
            name = k if k in ft else k.replace(".weight", ".base_layer.weight")
            assert torch.equal(v, ft[name]), k
    assert any("lora_B" in k and ft[k].abs().sum() > 0 for k in ft)  # the adapters trained


def test_a_finetuning_run_resumes(carla_small, pretrained, finetuned):
    out, _ = finetuned
    cli = _fit(
        FT, carla_small, out, 4, [f"--model.init_args.pretrained={pretrained}", f"--ckpt_path={out}/ckpt/last.ckpt"]
    )
    assert cli.trainer.global_step == 4


def test_the_shipped_cpu_finetuning_job_fits(carla_small, pretrained, tmp_path):
    """configs/finetune/carla_tiny.yaml as a user launches it (its model, rig, losses and schedule), on carla_small's
    box and the debug checkpoint's tokenizer, cut to two steps."""
    box = [f"--data.init_args.bev.{k}={list(v)}" for k, v in (("x_range", PAPER_BEV.x_range),
           ("y_range", PAPER_BEV.y_range), ("raster_size", PAPER_BEV.raster_size))]  # fmt: skip
    shipped = [str(ROOT / "configs/finetune/base.yaml"), str(ROOT / "configs/finetune/carla_tiny.yaml")]
    cli = _fit(shipped, carla_small, tmp_path, 2, [
        f"--model.init_args.pretrained={pretrained}", *box, "--data.init_args.tokenizer.point_order=paper",
        "--data.init_args.num_workers=0", "--model.init_args.num_eval_samples=2",
        "--trainer.logger=lightning.pytorch.loggers.CSVLogger", f"--trainer.logger.save_dir={tmp_path}",
    ])  # fmt: skip
    assert cli.trainer.global_step == 2
    assert cli.model.hparams.scheme == "lora" and cli.model.bev_encoder.backbone is not None
    assert (tmp_path / "ckpt" / "last.ckpt").is_file()


def test_a_mismatched_tokenizer_fails_naming_the_field(carla_small, pretrained, tmp_path):
    with pytest.raises(ValueError, match=r"tokenizer\.max_lanes: checkpoint 60, command line 40"):
        _fit(FT, carla_small, tmp_path, 1, [f"--model.init_args.pretrained={pretrained}",
                                           "--data.init_args.tokenizer.max_lanes=40"])  # fmt: skip


@pytest.fixture(scope="module")
def olv2_b(carla_small, tmp_path_factory):
    root = tmp_path_factory.mktemp("olv2_B")
    plain = RenderConfig(vehicles=(0, 0))
    cfg = ExportConfig(data_dir=str(carla_small), output_dir=str(root), subset="B", scale=0.0625, limit=4,
                       splits={"val": "validation"}, frames_per_segment=2, render=plain)  # fmt: skip
    export(cfg)
    return root


def _predict(ckpt, olv2_b, sub_path, subcommand="predict", extra=()):
    """`cli.py predict` (or validate) of the exported subset-B frames from a fine-tuned checkpoint alone."""
    return cli_main(
        [
            subcommand,
            *_configs(FT),
            f"--ckpt_path={ckpt}",
            "--data=topogpt.data.openlanev2.datamodule.OpenLaneV2DataModule",
            f"--data.init_args.root={olv2_b}",
            "--data.init_args.subset=B",
            "--data.init_args.image_scale=0.5",
            "--data.init_args.batch_size=2",
            "--data.init_args.num_workers=0",
            "--data.init_args.tokenizer.max_lanes=60",
            "--trainer.fast_dev_run=false",
            *(
                ("--trainer.callbacks+=topogpt.lightning.submission.SubmissionWriter",
                 f"--trainer.callbacks.output={sub_path}")
                if subcommand == "predict"
                else ("--trainer.limit_val_batches=1",)
            ),
            *extra,
        ]
    )  # fmt: skip


def test_predict_writes_a_submission_that_evaluate_and_the_devkit_score_alike(
    pretrained, finetuned, olv2_b, tmp_path, devkit_missing
):
    out, _ = finetuned
    sub_path = tmp_path / "submission.pkl"
    _predict(f"{out}/ckpt/last.ckpt", olv2_b, sub_path)
    sub = pickle.loads(sub_path.read_bytes())
    gt_path = olv2_b / "data_dict_subset_B_val.pkl"
    gt = pickle.loads(gt_path.read_bytes())
    assert set(sub["results"]) == set(gt)  # every exported frame predicted, keyed by its token
    frame = next(iter(sub["results"].values()))["predictions"]
    m = len(frame["lane_centerline"])
    assert frame["topology_lclc"].shape == (m, m)
    assert all(lane["points"].shape == (11, 3) and 0 < lane["confidence"] <= 1 for lane in frame["lane_centerline"])

    sys.path.insert(0, str(ROOT / "tests/unit/metrics"))
    import devkit_oracle

    from topogpt import evaluate as ev

    kit, why = devkit_oracle.load_devkit()
    if kit is None:
        devkit_missing(why)
    # the predicted submission, and the GT written back through the same writer (a non-trivial score)
    from topogpt.data.openlanev2.datamodule import OpenLaneV2Index
    from topogpt.data.openlanev2.format import submission, write_submission

    index = OpenLaneV2Index.read(olv2_b, "B", "val")
    gt_sub = write_submission(tmp_path / "gt_sub.pkl", submission([index.graph(i) for i in range(len(index))]))
    for path in (sub_path, gt_sub):
        res = ev.evaluate(ev.read_ground_truth(gt_path), ev.read_predictions(path)[1], progress=False)
        gts = {k: v["annotation"] for k, v in gt.items()}
        preds = {k: v["predictions"] for k, v in pickle.loads(path.read_bytes())["results"].items()}
        want = devkit_oracle.devkit_lane_metrics(devkit_oracle.devkit_pinned(True), gts, preds)
        assert res["DET_l"] == pytest.approx(want["DET_l"], abs=1e-9)
        assert res["TOP_ll"] == pytest.approx(want["TOP_ll"], abs=1e-9)
    assert res["DET_l"] > 0.9 and np.isfinite(res["TOP_ll"])  # the GT through the writer scores (near) perfectly


def test_a_finetuned_checkpoint_stands_alone(carla_small, pretrained, olv2_b, tmp_path):
    """With its pre-training file deleted, a fine-tuned checkpoint loads (`load_from_checkpoint`, the Hugging Face
    layout), validates, predicts the same submission as before the deletion, and resumes."""
    import shutil

    from topogpt.lightning.finetune import FinetuneModule

    own = tmp_path / "pretrained.ckpt"
    shutil.copy(pretrained, own)
    out = tmp_path / "ft"
    _fit(FT, carla_small, out, 2, [f"--model.init_args.pretrained={own}"])
    ckpt = out / "ckpt" / "last.ckpt"
    saved = torch.load(ckpt, map_location="cpu", weights_only=True)
    assert saved["hyper_parameters"]["pretrained"] is None and saved["pretrained_from"] == str(own)
    assert any(k.startswith("encoder.") for k in saved["state_dict"])  # the frozen scene encoder too
    before = _predict(ckpt, olv2_b, tmp_path / "before.pkl")
    assert before.model.pretrained_from == str(own)
    own.unlink()

    after = _predict(ckpt, olv2_b, tmp_path / "after.pkl")
    a, b = (pickle.loads((tmp_path / f"{n}.pkl").read_bytes())["results"] for n in ("before", "after"))
    assert a.keys() == b.keys() and a
    for token in a:
        pa, pb = a[token]["predictions"], b[token]["predictions"]
        assert np.array_equal(pa["topology_lclc"], pb["topology_lclc"])
        assert [lane["points"].tolist() for lane in pa["lane_centerline"]] == [
            lane["points"].tolist() for lane in pb["lane_centerline"]
        ]
    val = _predict(ckpt, olv2_b, None, "validate")
    assert val.trainer.state.finished and np.isfinite(float(val.trainer.callback_metrics["val/loss"]))
    # resuming needs no pre-training file either, even when the command line still names it
    cli = _fit(FT, carla_small, out, 3, [f"--model.init_args.pretrained={own}", f"--ckpt_path={ckpt}"])
    assert cli.trainer.global_step == 3

    module = FinetuneModule.load_from_checkpoint(ckpt, map_location="cpu")
    batch = next(iter(after.datamodule.predict_dataloader()))
    graphs = module.predict_graphs(batch)
    hub = tmp_path / "hub"
    module.save_pretrained(hub)
    assert sorted(p.name for p in hub.iterdir()) == ["README.md", "config.json", "model.safetensors"]
    loaded = FinetuneModule.from_pretrained(hub)
    mine, theirs = module.state_dict(), loaded.state_dict()
    assert mine.keys() == theirs.keys() and all(torch.equal(mine[k], theirs[k]) for k in mine)
    for g, h in zip(graphs, loaded.predict_graphs(batch), strict=True):
        assert np.array_equal(g.lanes, h.lanes) and np.array_equal(g.edges, h.edges)
    (hub / "model.safetensors").unlink()
    with pytest.raises(FileNotFoundError, match="no model.safetensors"):
        FinetuneModule.from_pretrained(hub)
