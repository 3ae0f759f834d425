"""Checkpoint files read without running code, and checked against the model they are loaded into.

    ckpt = load_checkpoint("runs/.../last.ckpt")          # a dict; the weights memory-mapped, not read
    check_model_matches(ckpt, model, where="--ckpt_path runs/.../last.ckpt")

`load_checkpoint` unpickles with `torch.load(weights_only=True)`: tensors, containers and plain Python values
only, so a file whose pickle names any other global (a `__reduce__` that would call `os.system`, say) is refused
before anything in it runs. The Lightning checkpoints of this project hold nothing else: PretrainModule saves
its hyper-parameters as plain data (`save_hyperparameters` + `hparams.update`), the DataModule's are the parsed
init args, and the loops / callbacks / optimizer states are dicts of tensors and numbers. `SAFE_GLOBALS` adds the
few harmless types a hand-made checkpoint may carry (a `pathlib` path). Every failure is a `CheckpointError`
naming the file: a text file, a truncated or empty one, one that is not a dict.

Lightning 2.6.6 itself loads `Trainer.fit(ckpt_path=...)` through `torch.load(weights_only=None)`
(`lightning.fabric.utilities.cloud_io._load` from the strategy's `load_checkpoint`), which torch >= 2.6 takes as
weights_only=True, unless `TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD=1` is set, which turns it into a full unpickling.
The CLI checks `--ckpt_path` with `load_checkpoint` before Lightning opens it (`topogpt.cli`), whatever the
environment.

`check_model_matches` compares a checkpoint with the model it is about to be loaded into: the model class, the
architecture hyper-parameters (`MODEL_HPARAMS`, field by field), then the shapes of the parameters both have;
each difference is named with both values.
"""

from __future__ import annotations

import pathlib
import pickle
import re
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

SAFE_GLOBALS: tuple[type, ...] = (
    pathlib.PosixPath,
    pathlib.PurePosixPath,
    pathlib.WindowsPath,
    pathlib.PureWindowsPath,
)
"""Types beyond torch's weights_only set that a checkpoint may hold; building one runs no code of the file's."""

MODEL_HPARAMS = ("config", "point_heads", "bev", "tokenizer")
"""The hyper-parameters that define the network (PretrainModule: the resolved ModelConfig without its data fields,
the point-heads variant, the BEV grid, the tokenizer options). The others (loss weights, evaluation and decoding
settings) may change when a run is resumed."""

IGNORED_FIELDS = ("config.name", "config.attention_kernel", "config.dropout", "config.init_std")
"""`ModelConfig` fields that leave the trained network what it is, so a resumed run may change them: the preset's
label, the attention kernel (float rounding only), dropout (a training regulariser, like the loss settings) and
the initialisation scale (unused when weights are loaded)."""


def is_finetune_checkpoint(ckpt: Mapping[str, Any]) -> bool:
    """Whether a checkpoint is a FinetuneModule's (its hyper-parameters hold a fine-tuning scheme and adapter)."""
    hp = ckpt.get("hyper_parameters")
    return isinstance(hp, Mapping) and "scheme" in hp and "adapter" in hp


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
    (`topogpt.lightning.legacy`). `_class_path` (written by LightningCLI) is compared where both have it.
    """
    from topogpt.lightning.legacy import is_legacy, upgrade_hparams

    have, want = dict(ckpt_hparams), dict(model_hparams)
    if is_legacy({"hyper_parameters": have}):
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
    from topogpt.lightning.legacy import rename_state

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
