"""Checkpoints written before the BEV grid and the point-heads variant (topogpt <= commit 0461e14) load here.

`PretrainModule.load_from_checkpoint` and resuming with `--ckpt_path` apply this mapping to such a checkpoint
(one without `hyper_parameters.bev`); nothing else changes, so the upgraded module computes the same logits:

- hyper-parameters `tokenizer.x_range`, `y_range`, `n_bins_x`, `n_bins_y` -> `bev.x_range`, ... (the same keys);
- `config.raster_size` -> `bev.raster_size`; `config.vocab_size`, `block_size`, `point_grid` -> derived from
  `bev` and `tokenizer`;
- `config.point_axis_embedding`, `point_axis_head`, `point_scene_head`, `point_scene_embedding` (all four true)
  -> `point_heads` (the `ALSTWithPointHeads` variant); `config.point_scene_dim` -> `point_heads.pointer_dim`;
- state `alst.scene_point.*` -> `alst.pointer.*`; state `endpoint_head.*` -> `endpoint_loss.head.*`;
- optimizer states, in the old parameter order -> the same states, in the new order (resuming continues exactly).

Options that were removed refuse a checkpoint that used them: `config.encoder_coords`, `tokenizer.bezier_param`
other than "chord", `label_smoothing` other than 0, and point-head flags other than all four together.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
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


def reorder_optimizer_state(
    state: dict[str, Any], old_groups: Sequence[Sequence[str]], new_groups: Sequence[Sequence[str]]
) -> dict[str, Any]:
    """An optimizer state dict whose groups list parameters `old_groups` (names, in order), re-indexed for
    `new_groups` (the same names per group, another order). torch keys the per-parameter states by position."""
    old_index = {name: i for i, name in enumerate(n for g in old_groups for n in g)}
    new_index = {name: i for i, name in enumerate(n for g in new_groups for n in g)}
    groups = state["param_groups"]
    if len(groups) != len(new_groups) or any(
        sorted(o) != sorted(n) for o, n in zip(old_groups, new_groups, strict=True)
    ):
        raise ValueError("optimizer state: the checkpoint's parameter groups do not hold this model's parameters")
    per_param = state["state"]
    moved = {new_index[n]: per_param[old_index[n]] for n in new_index if old_index[n] in per_param}
    new_param_groups = [
        {**g, "params": [new_index[n] for n in names]} for g, names in zip(groups, new_groups, strict=True)
    ]
    return {"state": moved, "param_groups": new_param_groups}


def upgrade_checkpoint(
    checkpoint: dict[str, Any],
    group_names: Callable[[Sequence[tuple[str, int]]], list[list[str]]],
    new_groups: list[list[str]] | None = None,
    where: str = "checkpoint",
) -> dict[str, Any]:
    """Upgrade a legacy checkpoint dict in place: hyper-parameters, state names and (given `new_groups`, the
    model's optimizer groups by name) the optimizer states.

    Args:
        checkpoint: a Lightning checkpoint dict with `is_legacy(checkpoint)`.
        group_names: the module's grouping rule: (name, ndim) pairs in parameter order -> names per group.
        new_groups: the names per optimizer group of the model the states are for (None: drop nothing, keep the
            optimizer states as they are, e.g. when only the weights are loaded).
        where: the file, for error messages.
    """
    checkpoint["hyper_parameters"] = upgrade_hparams(checkpoint["hyper_parameters"], where)
    old = checkpoint["state_dict"]
    old_params = [(k, v.ndim) for k, v in old.items()]  # no persistent buffers: every entry is a parameter
    checkpoint["state_dict"] = rename_state(old)
    if new_groups is not None and checkpoint.get("optimizer_states"):
        renamed = [(next(iter(rename_state({k: None}))), nd) for k, nd in old_params]
        old_groups = group_names(renamed)
        checkpoint["optimizer_states"] = [
            reorder_optimizer_state(s, old_groups, new_groups) for s in checkpoint["optimizer_states"]
        ]
    checkpoint["topogpt_upgraded_from_legacy"] = True
    return checkpoint
