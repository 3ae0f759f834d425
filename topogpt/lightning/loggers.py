"""Loggers: Lightning's `WandbLogger`, online only where W&B can take the run (a sweep agent, a logged-in machine)."""

from __future__ import annotations

import configparser
import netrc
import os
from pathlib import Path
from urllib.parse import urlsplit

from lightning.pytorch.loggers import WandbLogger as _LightningWandbLogger

DEFAULT_BASE_URL = "https://api.wandb.ai"


def _base_url() -> str:
    """The W&B server: WANDB_BASE_URL, else `base_url` of the global settings file `wandb login --host` writes."""
    if url := os.environ.get("WANDB_BASE_URL"):
        return url
    config_dir = Path(os.environ.get("WANDB_CONFIG_DIR") or "~/.config/wandb").expanduser()
    parser = configparser.ConfigParser()
    try:
        parser.read(config_dir / "settings")
    except configparser.Error:
        return DEFAULT_BASE_URL
    return parser.get("default", "base_url", fallback=DEFAULT_BASE_URL)


def _netrc_path() -> Path:
    """The netrc file wandb reads and `wandb login` writes: $NETRC, else ~/.netrc, else ~/_netrc."""
    if path := os.environ.get("NETRC"):
        return Path(path).expanduser()
    unix = Path("~/.netrc").expanduser()
    windows = Path("~/_netrc").expanduser()
    return windows if not unix.exists() and windows.exists() else unix


def wandb_credentials_present() -> bool:
    """Whether W&B credentials are configured: WANDB_API_KEY / WANDB_IDENTITY_TOKEN_FILE, or a netrc API key.

    The netrc entry must be for the configured server's host (`_base_url`), as `wandb login` writes it. Nothing
    is sent anywhere: the key is not checked against the server.
    """
    if os.environ.get("WANDB_API_KEY") or os.environ.get("WANDB_IDENTITY_TOKEN_FILE"):
        return True
    host = urlsplit(_base_url()).netloc
    try:
        creds = netrc.netrc(_netrc_path()).authenticators(host) if host else None
    except (OSError, netrc.NetrcParseError):
        return False
    return bool(creds and creds[2])


def resolve_offline(offline: bool | None = None) -> bool:
    """`WandbLogger`'s offline flag: `offline` when given, else the rule in `WandbLogger`'s docstring."""
    if offline is not None:
        return offline
    mode = os.environ.get("WANDB_MODE", "").strip().lower()
    if mode in ("offline", "dryrun"):
        return True
    if mode in ("online", "run", "disabled"):  # disabled: left to wandb, which then logs nothing at all
        return False
    if os.environ.get("WANDB_SWEEP_ID"):  # set by `wandb agent` for the runs it starts
        return False
    return not wandb_credentials_present()


class WandbLogger(_LightningWandbLogger):
    """Lightning's `WandbLogger`, online where a W&B server can take the run and offline elsewhere.

    `offline=None` (the default) decides when the logger is built, in this order:

    1. `WANDB_MODE`: `offline` / `dryrun` -> offline; `online` / `run` -> online; `disabled` -> left to wandb
       (no run is recorded).
    2. `WANDB_SWEEP_ID` set (a `wandb agent` started this run) -> online, so the run reports to its sweep.
    3. W&B credentials present (`WANDB_API_KEY` or `WANDB_IDENTITY_TOKEN_FILE` set, or an API key in the netrc
       file that `wandb login` writes, for the host of `WANDB_BASE_URL` or of the `base_url` in
       `~/.config/wandb/settings`, default api.wandb.ai) -> online.
    4. Otherwise offline: the run is kept under `save_dir`/wandb, `wandb sync` uploads it later.

    `offline=True` / `False` is used as given, as in Lightning. The choice is in `self.offline`.

    Args:
        offline: True / False as Lightning's; None = the rule above.
        **kwargs: Lightning's `WandbLogger` arguments (`project`, `save_dir`, `log_model`, ...).
    """

    def __init__(self, *, offline: bool | None = None, **kwargs) -> None:
        super().__init__(offline=resolve_offline(offline), **kwargs)

    @property
    def offline(self) -> bool:
        """Whether this logger runs wandb offline (the resolved flag)."""
        return self._offline
