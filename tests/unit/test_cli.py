"""topogpt.cli: the CPU bf16 fallback (the main job asks for bf16-mixed)."""

from pathlib import Path

import pytest
from jsonargparse import Namespace

import topogpt.cli as cli
from tests.configs.test_configs_parse import BASE, CONFIGS, _parse


@pytest.mark.parametrize(
    ("precision", "accelerator", "supported", "expected"),
    [
        ("bf16-mixed", "cpu", False, "32-true"),
        ("bf16-true", "cpu", False, "32-true"),
        ("bf16-mixed", "cpu", True, "bf16-mixed"),
        ("bf16-mixed", "gpu", False, "bf16-mixed"),  # GPUs are not this check's business
        ("32-true", "cpu", False, "32-true"),
    ],
)
def test_cpu_bf16_fallback(precision, accelerator, supported, expected, monkeypatch):
    monkeypatch.setattr(cli, "native_cpu_bf16", lambda: supported)
    trainer = Namespace(precision=precision, accelerator=accelerator)
    if expected != precision:
        with pytest.warns(UserWarning, match="without native bf16"):
            assert cli.cpu_bf16_fallback(trainer)
    else:
        assert not cli.cpu_bf16_fallback(trainer)
    assert trainer.precision == expected


def test_main_job_falls_back_to_fp32_on_a_cpu_without_bf16(monkeypatch):
    main_job = Path(CONFIGS) / "pretrain" / "carla_tiny.yaml"
    assert _parse(BASE, main_job).trainer.precision == ("bf16-mixed" if cli.native_cpu_bf16() else "32-true")
    monkeypatch.setattr(cli, "native_cpu_bf16", lambda: False)
    with pytest.warns(UserWarning, match="without native bf16"):
        assert _parse(BASE, main_job).trainer.precision == "32-true"


# ------------------------------------------------------------------------------------ --ckpt_path
TINY = Path(CONFIGS) / "debug" / "tiny.yaml"


def _tiny_args(tmp_path, *extra):
    """The tiny debug run; no data is read before the --ckpt_path checks (the data_dir does not exist)."""
    return [
        "--config",
        str(BASE),
        "--config",
        str(TINY),
        f"--data.init_args.data_dir={tmp_path / 'no-data'}",
        "--data.init_args.prepare_config=null",
        f"--trainer.default_root_dir={tmp_path}",
        "--trainer.logger=false",
        *extra,
    ]


def _save_tiny_checkpoint(path, *extra):
    """A checkpoint of the tiny debug model (as Lightning writes one: weights, hyper-parameters, version)."""
    import lightning as L
    import torch

    model = cli.cli_main(_tiny_args(path.parent, *extra), run=False).model
    ckpt = {
        "epoch": 0,
        "global_step": 0,
        "pytorch-lightning_version": L.__version__,
        "state_dict": model.state_dict(),
        "hyper_parameters": dict(model.hparams),
    }
    torch.save(ckpt, path)
    return path


class StopBeforeFit(Exception):
    pass


class CheckOnlyCLI(cli.TopoGPTCLI):
    """Runs the --ckpt_path checks of `fit`, then stops before Lightning fits."""

    def before_fit(self):
        super().before_fit()
        raise StopBeforeFit


def _fit(args, cls=cli.TopoGPTCLI):
    import lightning as L

    cls(
        L.LightningModule,
        L.LightningDataModule,
        subclass_mode_model=True,
        subclass_mode_data=True,
        args=["fit", *args],
        parser_kwargs={"default_env": False},
    )


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory):
    return _save_tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "n32.ckpt")


def test_ckpt_path_of_another_model_width_is_refused_naming_both_values(tiny_ckpt, tmp_path):
    from topogpt.checkpoints import CheckpointError

    args = _tiny_args(tmp_path, "--model.init_args.config.n_embd=64", f"--ckpt_path={tiny_ckpt}")
    with pytest.raises(CheckpointError) as err:
        _fit(args)
    msg = str(err.value)
    assert msg.startswith(f"--ckpt_path {tiny_ckpt}: the checkpoint's model is not the one this command line builds")
    assert "config.n_embd: checkpoint 32, command line 64" in msg


def test_ckpt_path_of_another_bev_grid_is_refused(tiny_ckpt, tmp_path):
    from topogpt.checkpoints import CheckpointError

    args = _tiny_args(tmp_path, "--data.init_args.bev.raster_size=[80,128]", f"--ckpt_path={tiny_ckpt}")
    with pytest.raises(CheckpointError, match=r"bev\.raster_size: checkpoint \[160, 256\], command line \[80, 128\]"):
        _fit(args)


def test_ckpt_path_of_the_same_model_passes_the_checks(tiny_ckpt, tmp_path):
    # e.g. another evaluation setting is not the model
    args = _tiny_args(tmp_path, "--model.init_args.eval_every_n_epochs=3", f"--ckpt_path={tiny_ckpt}")
    with pytest.raises(StopBeforeFit):
        _fit(args, CheckOnlyCLI)


def test_ckpt_path_last_is_checked_where_it_finds_a_file(tiny_ckpt, tmp_path):
    from topogpt.checkpoints import CheckpointError

    dirpath = tmp_path / "ckpts"
    dirpath.mkdir()
    (dirpath / "last.ckpt").write_bytes(tiny_ckpt.read_bytes())
    callback = [
        "--trainer.callbacks+=lightning.pytorch.callbacks.ModelCheckpoint",
        f"--trainer.callbacks.dirpath={dirpath}",
    ]
    args = _tiny_args(tmp_path, *callback, "--model.init_args.config.n_layer=3", "--ckpt_path=last")
    with pytest.raises(CheckpointError, match=rf"--ckpt_path last \({dirpath / 'last.ckpt'}\): .*\n  config\.n_layer"):
        _fit(args)


@pytest.mark.parametrize("kind", ["text", "truncated"])
def test_ckpt_path_to_an_unreadable_file_names_it(tiny_ckpt, tmp_path, kind):
    from topogpt.checkpoints import CheckpointError

    path = tmp_path / f"{kind}.ckpt"
    data = tiny_ckpt.read_bytes()
    path.write_bytes(b"epoch=3 step=100\n" if kind == "text" else data[: len(data) - 1000])
    with pytest.raises(CheckpointError, match=rf"{path}: not a readable PyTorch checkpoint"):
        _fit(_tiny_args(tmp_path, f"--ckpt_path={path}"))


@pytest.mark.parametrize("force_unsafe", [False, True], ids=["default", "TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD"])
def test_ckpt_path_that_would_run_code_is_refused(tmp_path, monkeypatch, force_unsafe):
    from tests.unit.test_checkpoints import malicious_checkpoint
    from topogpt.checkpoints import CheckpointError

    if force_unsafe:  # Lightning's own torch.load(weights_only=None) would unpickle everything
        monkeypatch.setenv("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", "1")
    marker = tmp_path / "marker"
    path = malicious_checkpoint(tmp_path / "evil.ckpt", marker)
    with pytest.raises(CheckpointError, match=r"evil\.ckpt: refused to load: its pickle needs posix\.system"):
        _fit(_tiny_args(tmp_path, f"--ckpt_path={path}"))
    assert not marker.exists()


def test_local_ckpt_path_leaves_lightning_keywords_and_urls_to_lightning(tmp_path):
    (tmp_path / "sharded").mkdir()
    (tmp_path / "sharded" / ".metadata").write_bytes(b"")  # a torch.distributed.checkpoint folder
    for value in (None, "", "last", "hpc", "best", "registry", "registry:my-model", "s3://bucket/x.ckpt"):
        assert cli.local_ckpt_path(value) is None, value
    assert cli.local_ckpt_path(tmp_path / "sharded") is None  # any other folder: test_clear_errors.py
    assert cli.local_ckpt_path(str(tmp_path / "x.ckpt")) == tmp_path / "x.ckpt"
