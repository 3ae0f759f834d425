"""Checkpoint files read without running code, and checked against the model they are loaded into.

    ckpt = load_checkpoint("runs/.../last.ckpt")          # a dict; the weights memory-mapped, not read
    check_model_matches(ckpt, model, where="--ckpt_path runs/.../last.ckpt")

`load_checkpoint` unpickles with `torch.load(weights_only=True)`: tensors, containers and plain Python values
only, so a file whose pickle names any other global (a `__reduce__` that would call `os.system`, say) is refused
before anything in it runs. The Lightning checkpoints of this project hold nothing else: PretrainModule saves
its hyper-parameters as plain data (`save_hyperparameters` + `hparams.update`), the DataModule's are the parsed
init args, and the loops / callbacks / optimizer states are dicts of tensors and numbers. `SAFE_GLOBALS` adds the
few harmless types a checkpoint may carry: a `pathlib` path, the settings dataclasses of a DataModule built in
Python. Every failure is a `CheckpointError` naming the file: a text file, a truncated or empty one, one that is
not a dict.

Lightning 2.6.6 itself loads `Trainer.fit(ckpt_path=...)` through `torch.load(weights_only=None)`
(`lightning.fabric.utilities.cloud_io._load` from the strategy's `load_checkpoint`), which torch >= 2.6 takes as
weights_only=True, unless `TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD=1` is set, which turns it into a full unpickling.
The CLI checks `--ckpt_path` with `load_checkpoint` before Lightning opens it (`topogpt.cli`), whatever the
environment.

`check_model_matches` compares a checkpoint with the model it is about to be loaded into: the model class, the
architecture hyper-parameters (`MODEL_HPARAMS`, field by field), then the shapes of the parameters both have;
each difference is named with both values.

`read_checkpoint` is what every loader calls (the CLI, PretrainModule, FinetuneModule, the tools): it reads the
file (`load_checkpoint`), upgrades a checkpoint of an earlier version in memory (`upgrade_checkpoint`, below) and,
when asked, checks its kind ("a PretrainModule checkpoint", "a FinetuneModule checkpoint"), each refusal a
`CheckpointError` naming the file and what is missing.

Checkpoints written before the BEV grid and the point-heads variant (topogpt <= commit 0461e14) load through a
documented key mapping (one without `hyper_parameters.bev`); nothing else changes, so the upgraded module computes
the same logits:

- hyper-parameters `tokenizer.x_range`, `y_range`, `n_bins_x`, `n_bins_y` -> `bev.x_range`, ... (the same keys);
- `config.raster_size` -> `bev.raster_size`; `config.vocab_size`, `block_size`, `point_grid` -> derived from
  `bev` and `tokenizer`;
- `config.point_axis_embedding`, `point_axis_head`, `point_scene_head`, `point_scene_embedding` (all four true)
  -> `point_heads` (the `ALSTWithPointHeads` variant); `config.point_scene_dim` -> `point_heads.pointer_dim`;
- state `alst.scene_point.*` -> `alst.pointer.*` (the endpoint head kept its name, `endpoint_head.*`);
- optimizer states stay as they are: the parameters keep their order (resuming continues exactly).

Options that were removed refuse a checkpoint that used them: `config.encoder_coords`, `tokenizer.bezier_param`
other than "chord", `label_smoothing` other than 0, and point-head flags other than all four together.
"""

from __future__ import annotations

import io
import pathlib
import pickle
import re
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from topogpt.config import DATA_FIELDS
from topogpt.data.batches.augment import ConditionDegradation, GlobalAugment
from topogpt.data.cameras.road import RenderConfig
from topogpt.data.cameras.sensors import SensorConfig
from topogpt.data.scene.bev import BEVGrid
from topogpt.data.scene.tokenizer import TokenizerConfig

SAFE_GLOBALS: tuple[type, ...] = (
    pathlib.PosixPath,
    pathlib.PurePosixPath,
    pathlib.WindowsPath,
    pathlib.PureWindowsPath,
    BEVGrid,
    TokenizerConfig,
    GlobalAugment,
    ConditionDegradation,
    SensorConfig,
    RenderConfig,
)
"""Types beyond torch's weights_only set that a checkpoint may hold; building one runs no code of the file's (the
unpickler makes the instance and sets its fields; no `__init__` runs). Besides paths, the settings dataclasses a
DataModule built in Python keeps among its hyper-parameters (the CLI stores them as plain data): a checkpoint of
`Trainer.fit(model, datamodule=CarlaDataModule(...))` loads like one of `cli.py fit`. Registered with torch too
(`add_safe_globals`), so Lightning's own `weights_only` load of `--ckpt_path` takes them."""

torch.serialization.add_safe_globals(list(SAFE_GLOBALS))

MODEL_HPARAMS = ("config", "point_heads", "bev", "tokenizer")
"""The hyper-parameters that define the network (PretrainModule: the resolved ModelConfig without its data fields,
the point-heads variant, the BEV grid, the tokenizer options). The others (loss weights, evaluation and decoding
settings) may change when a run is resumed."""

IGNORED_FIELDS = ("config.name", "config.attention_kernel", "config.dropout", "config.init_std")
"""`ModelConfig` fields that leave the trained network what it is, so a resumed run may change them: the preset's
label, the attention kernel (float rounding only), dropout (a training regulariser, like the loss settings) and
the initialisation scale (unused when weights are loaded)."""


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used; the message names the file and what is wrong with it."""


def load_checkpoint(path: str | Path, map_location: Any = "cpu", mmap: bool = True) -> dict[str, Any]:
    """A checkpoint dict, unpickled with weights_only=True (nothing in the file can run code).

    Args:
        path: a local checkpoint file.
        map_location: as for `torch.load`.
        mmap: memory-map the tensors (zip checkpoints, i.e. every `torch.save` since torch 1.6): only the
            metadata is read, so peeking at the hyper-parameters of a large checkpoint is cheap.

    Raises:
        CheckpointError: no such file; not a readable PyTorch checkpoint (text, truncated, empty); a pickle that
            names globals weights_only refuses (they are named); not a dict.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    zipped = zipfile.is_zipfile(path)
    try:
        with torch.serialization.safe_globals(list(SAFE_GLOBALS)):
            ckpt = torch.load(path, map_location=map_location, weights_only=True, mmap=mmap and zipped)
    except pickle.UnpicklingError as e:
        if "Weights only load failed" not in str(e):
            raise CheckpointError(f"{path}: not a readable PyTorch checkpoint ({_first_line(e)})") from e
        refused = _unsafe_globals(path) if zipped else []
        what = ", ".join(refused) if refused else _refused_global(e)
        raise CheckpointError(
            f"{path}: refused to load: its pickle needs {what}, which a checkpoint does not hold "
            "(unpickling it could run code; a topogpt checkpoint holds only tensors and plain data)"
        ) from e
    except Exception as e:  # noqa: BLE001 - anything torch.load raises on a bad file: not a checkpoint
        size = path.stat().st_size
        raise CheckpointError(
            f"{path}: not a readable PyTorch checkpoint ({size} bytes; {type(e).__name__}: {_first_line(e)}); "
            "is it truncated (an interrupted copy or save) or another kind of file?"
        ) from e
    if not isinstance(ckpt, dict):
        raise CheckpointError(f"{path}: not a Lightning checkpoint (holds a {type(ckpt).__name__}, not a dict)")
    return ckpt


def _first_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return text[0][:200] if text else repr(e)


def _unsafe_globals(path: Path) -> list[str]:
    """The globals of a zip checkpoint's pickle that weights_only refuses (read, never imported or called)."""
    try:
        allowed = {f"{t.__module__}.{t.__qualname__}" for t in SAFE_GLOBALS}
        return [g for g in torch.serialization.get_unsafe_globals_in_checkpoint(path) if g not in allowed]
    except Exception:  # noqa: BLE001 - only for the message
        return []


def _refused_global(e: BaseException) -> str:
    m = re.search(r"GLOBAL ([\w.]+)", str(e))
    return m.group(1) if m else "a global that weights_only does not allow"


# ------------------------------------------------------------------------------------ earlier versions
BEV_KEYS = ("x_range", "y_range", "n_bins_x", "n_bins_y")
POINT_FLAGS = ("point_axis_embedding", "point_axis_head", "point_scene_head", "point_scene_embedding")
STATE_RENAMES = (("alst.scene_point.", "alst.pointer."), ("endpoint_loss.head.", "endpoint_head."))


def is_legacy(checkpoint: Mapping[str, Any]) -> bool:
    """Whether a checkpoint dict of a PretrainModule predates today's names: hyper-parameters without the BEV grid
    (`upgrade_hparams`), or parameter names that `STATE_RENAMES` maps."""
    hp = checkpoint.get("hyper_parameters") or {}
    state = checkpoint.get("state_dict")
    old_names = isinstance(state, Mapping) and any(str(k).startswith(_OLD_PREFIXES) for k in state)
    return _legacy_hparams(hp) or old_names


def _legacy_hparams(hp: Mapping[str, Any]) -> bool:
    return isinstance(hp, Mapping) and "config" in hp and "bev" not in hp


_OLD_PREFIXES = tuple(old for old, _ in STATE_RENAMES)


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
            raise CheckpointError(
                f"{where}: hyper_parameters.config point heads {flags}: only all four together are kept "
                "(the ALSTWithPointHeads variant); this checkpoint's model no longer exists"
            )
        hp["point_heads"] = {"pointer_dim": int(pointer_dim)}
    if config.pop("encoder_coords", False):
        raise CheckpointError(f"{where}: hyper_parameters.config.encoder_coords=True, an option that was removed")
    if tokenizer.pop("bezier_param", "chord") != "chord":
        raise CheckpointError(
            f"{where}: hyper_parameters.tokenizer.bezier_param is not 'chord', an option that was removed"
        )
    if hp.pop("label_smoothing", 0.0):
        raise CheckpointError(f"{where}: hyper_parameters.label_smoothing is not 0, an option that was removed")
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
    """Upgrade a checkpoint dict of an earlier version in place (`is_legacy`): its hyper-parameters where they
    predate the BEV grid, its parameter names (`rename_state`); a current checkpoint is left as it is."""
    if _legacy_hparams(checkpoint.get("hyper_parameters") or {}):
        checkpoint["hyper_parameters"] = upgrade_hparams(checkpoint["hyper_parameters"], where)
    if isinstance(checkpoint.get("state_dict"), Mapping):
        checkpoint["state_dict"] = rename_state(dict(checkpoint["state_dict"]))
    return checkpoint


# ------------------------------------------------------------------------------------ kinds
PRETRAIN_HPARAMS = ("config", "bev", "tokenizer")
"""What a PretrainModule checkpoint's hyper-parameters hold (after `upgrade_checkpoint`), besides `alst.*` weights."""


def is_finetune_checkpoint(ckpt: Mapping[str, Any]) -> bool:
    """Whether a checkpoint is a FinetuneModule's (its hyper-parameters hold a fine-tuning scheme and adapter)."""
    hp = ckpt.get("hyper_parameters")
    return isinstance(hp, Mapping) and "scheme" in hp and "adapter" in hp


def is_pretrain_checkpoint(ckpt: Mapping[str, Any]) -> bool:
    """Whether a checkpoint is a PretrainModule's (today's or an upgraded earlier one: `PRETRAIN_HPARAMS` and ALST
    weights, and not a FinetuneModule's)."""
    return not _pretrain_lacks(ckpt) and not is_finetune_checkpoint(ckpt)


def _pretrain_lacks(ckpt: Mapping[str, Any]) -> str:
    hp, state = ckpt.get("hyper_parameters"), ckpt.get("state_dict")
    missing = [k for k in PRETRAIN_HPARAMS if not isinstance(hp, Mapping) or k not in hp]
    weights = (
        ""
        if isinstance(state, Mapping) and any(str(k).startswith("alst.") for k in state)
        else ("weights have no alst.*" if isinstance(state, Mapping) else "weights missing")
    )
    return "; ".join(([f"hyper-parameters lack {missing}"] if missing else []) + ([weights] if weights else []))


def check_kind(ckpt: Mapping[str, Any], kind: str, where: str) -> None:
    """Refuse a checkpoint that is not a Lightning checkpoint of `kind` ("pretrain" or "finetune").

    Raises:
        CheckpointError: naming `where`, what the checkpoint is instead and the flag that takes it.
    """
    missing = [k for k in ("state_dict", "hyper_parameters") if k not in ckpt]
    if missing:
        raise CheckpointError(f"{where}: not a Lightning checkpoint (missing field(s) {missing})")
    if kind == "pretrain":
        if is_finetune_checkpoint(ckpt):
            raise CheckpointError(
                f"{where}: a FinetuneModule checkpoint, not a PretrainModule one: resume or predict with it through "
                "--ckpt_path (it holds every weight); `pretrained` names the pre-training run's checkpoint"
            )
        lacks = _pretrain_lacks(ckpt)
        if lacks:
            raise CheckpointError(f"{where}: not a PretrainModule checkpoint ({lacks})")
    elif kind == "finetune":
        if not is_finetune_checkpoint(ckpt):
            what = "a PretrainModule checkpoint" if is_pretrain_checkpoint(ckpt) else "not a topogpt checkpoint"
            raise CheckpointError(
                f"{where}: {what}, not a FinetuneModule one (its hyper-parameters lack a scheme and an adapter)"
            )
    else:
        raise ValueError(f"check_kind: kind {kind!r}: use 'pretrain' or 'finetune'")


def read_checkpoint(
    path: str | Path, kind: str | None = None, where: str | None = None, mmap: bool = True
) -> dict[str, Any]:
    """A checkpoint dict read safely (`load_checkpoint`), upgraded when it is of an earlier version
    (`upgrade_checkpoint`) and, with `kind`, checked to be one (`check_kind`).

    Args:
        path: a local checkpoint file.
        kind: None (any), "pretrain" or "finetune".
        where: how errors name the file (default: its path), e.g. "--model.init_args.pretrained runs/x.ckpt".
        mmap: as for `load_checkpoint`; False reads the weights into memory (they are about to be used).
    """
    where = where or str(path)
    ckpt = load_checkpoint(path, mmap=mmap)
    if is_legacy(ckpt):
        upgrade_checkpoint(ckpt, where=where)
    if kind is not None:
        check_kind(ckpt, kind, where)
    return ckpt


def as_buffer(ckpt: Mapping[str, Any]) -> io.BytesIO:
    """A checkpoint dict as the bytes of a checkpoint file, for `load_from_checkpoint` (which takes a file object):
    what Lightning builds is what was read and checked here."""
    buf = io.BytesIO()
    torch.save(dict(ckpt), buf)
    buf.seek(0)
    return buf


# ------------------------------------------------------------------------------------ model comparison
def _plain(value: Any) -> Any:
    """Tuples as lists, mappings as dicts, numpy / torch scalars as Python numbers, recursively."""
    if isinstance(value, Mapping):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if hasattr(value, "item") and getattr(value, "ndim", None) == 0:
        return value.item()
    return value


def _diff(name: str, have: Any, want: Any, out: list[str]) -> None:
    if name in IGNORED_FIELDS:
        return
    if isinstance(have, dict) and isinstance(want, dict):
        # A field only one side has is left out: a checkpoint of an older version lacks the newer fields,
        # which take their defaults when it is loaded.
        for key in [k for k in want if k in have]:
            _diff(f"{name}.{key}", have[key], want[key], out)
    elif have != want:
        out.append(f"{name}: checkpoint {have!r}, command line {want!r}")


def field_mismatches(name: str, have: Any, want: Any) -> list[str]:
    """'name.field: checkpoint X, command line Y' for each field of two (nested) values that differs; fields only one
    side has and `IGNORED_FIELDS` are left out."""
    out: list[str] = []
    _diff(name, _plain(have), _plain(want), out)
    return out


def hparam_mismatches(ckpt_hparams: Mapping[str, Any], model_hparams: Mapping[str, Any]) -> list[str]:
    """'field: checkpoint X, command line Y' for each architecture field that differs (`MODEL_HPARAMS`).

    Fields are compared where both sides have them; the checkpoint of an earlier version is upgraded first
    (`upgrade_hparams`). `_class_path` (written by LightningCLI) is compared where both have it.
    """
    have, want = dict(ckpt_hparams), dict(model_hparams)
    if _legacy_hparams(have):
        have = upgrade_hparams(have, where="checkpoint")
    out: list[str] = []
    if "_class_path" in have and "_class_path" in want and have["_class_path"] != want["_class_path"]:
        out.append(f"model class: checkpoint {have['_class_path']}, command line {want['_class_path']}")
        return out  # another model: its fields do not compare
    for key in MODEL_HPARAMS:
        if key in have and key in want:
            _diff(key, _plain(have[key]), _plain(want[key]), out)
    return out


def shape_mismatches(ckpt_state: Mapping[str, Any], model: torch.nn.Module, limit: int = 5) -> list[str]:
    """'name: checkpoint (a, b), model (c, d)' for parameters / buffers both have with different shapes.

    Names only one side has are left to the strict `load_state_dict` (which lists them); lazy (uninitialised)
    parameters are skipped. At most `limit` lines, plus a count of the rest.
    """
    ckpt_state = rename_state(dict(ckpt_state))  # legacy names -> today's (identity for current checkpoints)
    out = []
    for name, tensor in model.state_dict().items():
        other = ckpt_state.get(name)
        if other is None or not hasattr(other, "shape") or torch.nn.parameter.is_lazy(tensor):
            continue
        if tuple(other.shape) != tuple(tensor.shape):
            out.append(f"{name}: checkpoint {tuple(other.shape)}, model {tuple(tensor.shape)}")
    if len(out) > limit:
        out = out[:limit] + [f"... and {len(out) - limit} more"]
    return out


def check_model_matches(ckpt: Mapping[str, Any], model: torch.nn.Module, where: str) -> None:
    """Refuse a checkpoint whose model is not `model` (`hparam_mismatches`, then `shape_mismatches`).

    Args:
        ckpt: a checkpoint dict (`load_checkpoint`).
        model: the module it will be loaded into (its `hparams`, where it has them, and its state dict).
        where: how the message names the checkpoint, e.g. "--ckpt_path runs/x/last.ckpt".

    Raises:
        CheckpointError: naming each differing field with the checkpoint's and the model's value.
    """
    hparams = ckpt.get("hyper_parameters")
    diffs = []
    if isinstance(hparams, Mapping) and hasattr(model, "hparams"):
        diffs = hparam_mismatches(hparams, model.hparams)
    if diffs:
        raise CheckpointError(
            f"{where}: the checkpoint's model is not the one this command line builds:\n  "
            + "\n  ".join(diffs)
            + "\nGive the run's own config (the config.yaml LightningCLI saved in its log directory) or the same "
            "overrides, or start a new run without --ckpt_path."
        )
    state = ckpt.get("state_dict")
    if isinstance(state, Mapping) and getattr(model, "strict_loading", True):
        shapes = shape_mismatches(state, model)
        if shapes:
            raise CheckpointError(
                f"{where}: the checkpoint's weights do not fit the model this command line builds:\n  "
                + "\n  ".join(shapes)
            )
