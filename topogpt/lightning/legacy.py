"""Checkpoints written before the BEV grid and the point-heads variant (topogpt <= commit 0461e14) load here.

`PretrainModule.load_from_checkpoint` and resuming with `--ckpt_path` apply this mapping to such a checkpoint
(one without `hyper_parameters.bev`); nothing else changes, so the upgraded module computes the same logits:

- hyper-parameters `tokenizer.x_range`, `y_range`, `n_bins_x`, `n_bins_y` -> `bev.x_range`, ... (the same keys);
- `config.raster_size` -> `bev.raster_size`; `config.vocab_size`, `block_size`, `point_grid` -> derived from
  `bev` and `tokenizer`;
- `config.point_axis_embedding`, `point_axis_head`, `point_scene_head`, `point_scene_embedding` (all four true)
  -> `point_heads` (the `ALSTWithPointHeads` variant); `config.point_scene_dim` -> `point_heads.pointer_dim`;
- state `alst.scene_point.*` -> `alst.pointer.*`; state `endpoint_head.*` -> `endpoint_loss.head.*`;
- optimizer states stay as they are: the parameters keep their order (resuming continues exactly).

Options that were removed refuse a checkpoint that used them: `config.encoder_coords`, `tokenizer.bezier_param`
other than "chord", `label_smoothing` other than 0, and point-head flags other than all four together.
"""

from __future__ import annotations

from typing import Any

from topogpt.config import DATA_FIELDS

BEV_KEYS = ("x_range", "y_range", "n_bins_x", "n_bins_y")
POINT_FLAGS = ("point_axis_embedding", "point_axis_head", "point_scene_head", "point_scene_embedding")
STATE_RENAMES = (("alst.scene_point.", "alst.pointer."), ("endpoint_head.", "endpoint_loss.head."))


def is_legacy(checkpoint: dict[str, Any]) -> bool:
    """Whether a Lightning checkpoint dict of a PretrainModule predates the BEV grid (no `bev` hyper-parameter)."""
    hp = checkpoint.get("hyper_parameters") or {}
    return "config" in hp and "bev" not in hp


def upgrade_hparams(hp: dict[str, Any], where: str = "checkpoint") -> dict[str, Any]:
    """The hyper-parameters of a legacy PretrainModule under today's names (see the module docstring)."""
    hp = dict(hp)
    config = dict(hp.pop("config") or {})
    tokenizer = dict(hp.get("tokenizer") or {})
    bev = {k: tokenizer.pop(k) for k in BEV_KEYS if k in tokenizer}
    if "raster_size" in config:
        bev["raster_size"] = config.pop("raster_size")
    flags = {f: bool(config.pop(f, False)) for f in POINT_FLAGS}
    pointer_dim = config.pop("point_scene_dim", 32)
    config.pop("point_grid", None)
    if any(flags.values()):
        if not all(flags.values()):
            raise ValueError(
                f"{where}: hyper_parameters.config point heads {flags}: only all four together are kept "
                "(the ALSTWithPointHeads variant); this checkpoint's model no longer exists"
            )
        hp["point_heads"] = {"pointer_dim": int(pointer_dim)}
    if config.pop("encoder_coords", False):
        raise ValueError(f"{where}: hyper_parameters.config.encoder_coords=True, an option that was removed")
    if tokenizer.pop("bezier_param", "chord") != "chord":
        raise ValueError(f"{where}: hyper_parameters.tokenizer.bezier_param is not 'chord', an option that was removed")
    if hp.pop("label_smoothing", 0.0):
        raise ValueError(f"{where}: hyper_parameters.label_smoothing is not 0, an option that was removed")
    for k in DATA_FIELDS:
        config.pop(k, None)  # derived from bev and tokenizer
    hp.update(config=config, tokenizer=tokenizer, bev=bev)
    return hp


def rename_state(state_dict: dict[str, Any]) -> dict[str, Any]:
    """A state dict under today's parameter names (`STATE_RENAMES`), in the same order."""
    out = {}
    for key, value in state_dict.items():
        for old, new in STATE_RENAMES:
            if key.startswith(old):
                key = new + key[len(old) :]
        out[key] = value
    return out


def upgrade_checkpoint(checkpoint: dict[str, Any], where: str = "checkpoint") -> dict[str, Any]:
    """Upgrade a legacy checkpoint dict in place: its hyper-parameters and its state names (`is_legacy` first)."""
    checkpoint["hyper_parameters"] = upgrade_hparams(checkpoint["hyper_parameters"], where)
    checkpoint["state_dict"] = rename_state(checkpoint["state_dict"])
    return checkpoint
