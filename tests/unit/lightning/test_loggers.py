"""`WandbLogger` goes online under a sweep agent or with W&B credentials, offline otherwise (nothing is sent here)."""

import pytest
from lightning.fabric.utilities.exceptions import MisconfigurationException
from lightning.pytorch.cli import instantiate_class

from topogpt.lightning.loggers import WandbLogger, resolve_offline, wandb_credentials_present

ENV = ("WANDB_MODE", "WANDB_SWEEP_ID", "WANDB_API_KEY", "WANDB_IDENTITY_TOKEN_FILE", "WANDB_BASE_URL")


@pytest.fixture
def bare(monkeypatch, tmp_path):
    """A machine with no W&B settings: no W&B variables, an empty home, no netrc, no settings file."""
    for name in ENV:
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.setenv("NETRC", str(tmp_path / ".netrc"))
    monkeypatch.setenv("WANDB_CONFIG_DIR", str(tmp_path / "wandb_config"))
    return tmp_path


def _login(home, host="api.wandb.ai", key="k" * 40):
    """What `wandb login` leaves behind: a netrc entry for the server's host."""
    (home / ".netrc").write_text(f"machine {host}\n  login user\n  password {key}\n")


def test_a_bare_machine_logs_offline(bare):
    assert not wandb_credentials_present() and resolve_offline() is True
    assert WandbLogger(project="topogpt", save_dir=str(bare)).offline is True


def test_a_sweep_agent_run_logs_online(bare, monkeypatch):
    monkeypatch.setenv("WANDB_SWEEP_ID", "abc123")
    assert resolve_offline() is False and WandbLogger(project="topogpt").offline is False


@pytest.mark.parametrize("how", ["api_key", "identity_token", "netrc"])
def test_credentials_make_it_online(bare, monkeypatch, how):
    if how == "api_key":
        monkeypatch.setenv("WANDB_API_KEY", "k" * 40)
    elif how == "identity_token":
        monkeypatch.setenv("WANDB_IDENTITY_TOKEN_FILE", str(bare / "token"))
    else:
        _login(bare)
    assert wandb_credentials_present() and resolve_offline() is False


def test_netrc_counts_only_for_the_configured_server(bare, monkeypatch):
    _login(bare, host="wandb.example.org")
    assert resolve_offline() is True  # a key for another host than api.wandb.ai
    monkeypatch.setenv("WANDB_BASE_URL", "https://wandb.example.org")
    assert resolve_offline() is False
    monkeypatch.delenv("WANDB_BASE_URL")
    (bare / "wandb_config").mkdir()
    (bare / "wandb_config" / "settings").write_text("[default]\nbase_url = https://wandb.example.org\n")
    assert resolve_offline() is False  # `wandb login --host` writes base_url into the settings file


def test_a_netrc_entry_without_a_key_or_unreadable_is_offline(bare):
    (bare / ".netrc").write_text("machine api.wandb.ai\n  login user\n  password \n")
    assert resolve_offline() is True
    (bare / ".netrc").write_text("machine\n")  # a parse error
    assert resolve_offline() is True


@pytest.mark.parametrize(
    ("mode", "offline"), [("offline", True), ("dryrun", True), ("online", False), ("run", False), ("disabled", False)]
)
def test_wandb_mode_decides_before_sweep_and_credentials(bare, monkeypatch, mode, offline):
    monkeypatch.setenv("WANDB_MODE", mode)
    monkeypatch.setenv("WANDB_SWEEP_ID", "abc123")
    if offline:
        monkeypatch.setenv("WANDB_API_KEY", "k" * 40)
    assert resolve_offline() is offline


@pytest.mark.parametrize("given", [True, False])
def test_an_explicit_offline_is_used_as_given(bare, monkeypatch, given):
    monkeypatch.setenv("WANDB_SWEEP_ID", "abc123")
    monkeypatch.setenv("WANDB_MODE", "offline")
    assert resolve_offline(given) is given and WandbLogger(offline=given).offline is given


def test_log_model_needs_online_as_in_lightning(bare, monkeypatch):
    with pytest.raises(MisconfigurationException, match="offline"):
        WandbLogger(log_model=True)  # offline on a bare machine
    monkeypatch.setenv("WANDB_SWEEP_ID", "abc123")
    assert WandbLogger(log_model=True).offline is False


def test_base_config_builds_it_with_the_rule(bare, monkeypatch):
    from tests.configs.test_configs_parse import BASE, _parse

    spec = _parse(BASE).trainer.logger[0].as_dict()
    assert spec["class_path"] == "topogpt.lightning.loggers.WandbLogger" and spec["init_args"]["offline"] is None
    logger = instantiate_class((), spec)
    assert logger.offline is True and logger.name == "topogpt" and logger.save_dir == "runs"
    monkeypatch.setenv("WANDB_SWEEP_ID", "abc123")
    assert instantiate_class((), spec).offline is False
