"""prepare's work units on disk (`<output_dir>/.work/`): numpy `.npz` files that hold no code.

A data folder is user input, and a rerun of prepare reads the units it finds there, so they are never pickles
(unpickling a file can run any code in it). Each unit is one `.npz`, read with `allow_pickle=False`: its arrays,
plus a `meta` member, the UTF-8 bytes of a JSON document (as a uint8 array) holding everything that is not an
array (names, mark types, counts) and where each piece of an array lies. A file that is not such a unit (a
pickle renamed, an object array, a damaged zip) raises `CacheError` naming it.

- map unit `maps/<key>.npz` (`save_map_unit` / `load_map_unit`): the merged GlobalMaps of one input file, each
  with its scene poses and summary; a list of per-lane polylines is stored as one concatenated array and the
  lanes' point counts.
- scene unit `scenes/<key>_<chunk>.npz` (`save_scene_unit` / `load_scene_unit`): the shard records of one unit
  (shards.py), each array field concatenated over the records along its first axis; the JSON keeps every
  record's fields in their order (litdata writes them in that order) and their scalar values.

Files are written atomically (tmp + fsync + rename), so a unit exists only when complete.
"""

from __future__ import annotations

import json
import os
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from topogpt.data.maps.sources.base import GlobalMap

#: `format` of a unit's meta JSON, and its version.
FORMAT = "topogpt.prepare.unit"
VERSION = 1
#: The suffix of a unit file; `LEGACY_SUFFIX` is the pickle format of before, never read.
SUFFIX = ".npz"
LEGACY_SUFFIX = ".pkl"

# The GlobalMap fields, by how they are stored (tests/unit/data/test_cache.py checks that none is left out).
_RAGGED = ("lanes", "left", "right")  # lists of (K_i, 2) arrays (left / right optional)
_ARRAYS = ("ids", "edges", "is_intersection", "rings", "poses")  # arrays (is_intersection / poses optional)
_JSON = ("name", "source", "left_marks", "right_marks", "pose_logs", "skips")  # JSON values


class CacheError(ValueError):
    """A work unit that is not one prepare wrote (the message names the file)."""


# ---------------------------------------------------------------------------------------------- files
def _write(path: str | Path, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> None:
    """Write `arrays` and the JSON `meta` as one .npz, atomically (tmp + fsync + rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = json.dumps({"format": FORMAT, "version": VERSION, **meta}).encode()
    members = {**arrays, "meta": np.frombuffer(blob, dtype=np.uint8)}
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        np.savez(f, **members)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


_REDO = "remove it (or rerun prepare with --overwrite true) to make it again"


def _read(path: str | Path, kind: str) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """(arrays, meta) of a unit written by `_write`; CacheError when the file is not such a unit."""
    if Path(path).suffix != SUFFIX:
        raise CacheError(f"{path}: not a work unit ({SUFFIX}); prepare never reads other files")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        meta = json.loads(arrays.pop("meta").tobytes().decode())
    except (OSError, ValueError, KeyError, zipfile.BadZipFile, UnicodeDecodeError, EOFError) as e:
        raise CacheError(f"{path}: not a readable work unit ({type(e).__name__}: {e}); {_REDO}") from e
    if not isinstance(meta, dict) or meta.get("format") != FORMAT or meta.get("kind") != kind:
        raise CacheError(f"{path}: not a {kind} unit of prepare (meta: format / kind); {_REDO}")
    if meta.get("version") != VERSION:
        raise CacheError(f"{path}: work unit version {meta.get('version')!r}, this prepare writes {VERSION}; {_REDO}")
    return arrays, meta


# ---------------------------------------------------------------------------------------------- map units
def _pack_map(g: GlobalMap, prefix: str, arrays: dict[str, np.ndarray]) -> dict[str, Any]:
    """Put the arrays of `g` into `arrays` (names `<prefix><field>`); returns its JSON fields."""
    for f in _RAGGED:
        parts = getattr(g, f)
        if parts is not None:
            arrays[prefix + f] = np.concatenate(parts) if parts else np.zeros((0, 2))
            arrays[f"{prefix}{f}.counts"] = np.array([len(p) for p in parts], dtype=np.int64)
    for f in _ARRAYS:
        if getattr(g, f) is not None:
            arrays[prefix + f] = np.asarray(getattr(g, f))
    return {f: getattr(g, f) for f in _JSON}


def _unpack_map(arrays: dict[str, np.ndarray], prefix: str, fields: dict[str, Any]) -> GlobalMap:
    """The GlobalMap that `_pack_map` stored under `prefix`."""
    kw: dict[str, Any] = {f: fields[f] for f in _JSON}
    for f in _RAGGED:
        flat = arrays.get(prefix + f)
        if flat is not None:
            counts = arrays[f"{prefix}{f}.counts"]
            kw[f] = np.split(flat, np.cumsum(counts)[:-1]) if len(counts) else []
    for f in _ARRAYS:
        kw[f] = arrays.get(prefix + f)
    return GlobalMap(**kw)


def save_map_unit(path: str | Path, source_path: str, entries: list[dict[str, Any]]) -> None:
    """Write a map unit: the entries ({"map": GlobalMap, "poses": (P, 3), "summary": dict}) of one input file."""
    arrays: dict[str, np.ndarray] = {}
    metas = []
    for i, e in enumerate(entries):
        fields = _pack_map(e["map"], f"{i}/map/", arrays)
        arrays[f"{i}/poses"] = np.asarray(e["poses"])
        metas.append({"map": fields, "summary": e["summary"]})
    _write(path, arrays, {"kind": "map", "path": source_path, "entries": metas})


def load_map_unit(path: str | Path) -> list[dict[str, Any]]:
    """The entries of a map unit (`save_map_unit`), read without unpickling anything."""
    arrays, meta = _read(path, "map")
    try:
        return [
            {"map": _unpack_map(arrays, f"{i}/map/", m["map"]), "poses": arrays[f"{i}/poses"], "summary": m["summary"]}
            for i, m in enumerate(meta["entries"])
        ]
    except (KeyError, TypeError, ValueError) as e:
        raise CacheError(f"{path}: a damaged map unit ({type(e).__name__}: {e}); {_REDO}") from e


# ---------------------------------------------------------------------------------------------- scene units
def save_scene_unit(path: str | Path, records: list[dict[str, Any]]) -> None:
    """Write a scene unit: shard records whose values are arrays (at least 1-D) or JSON scalars (str, int, ...)."""
    parts: dict[str, list[np.ndarray]] = {}
    rows: dict[str, int] = {}
    layout = []
    for rec in records:
        fields: list[list] = []
        for k, v in rec.items():
            if isinstance(v, np.ndarray):
                if v.ndim == 0:
                    raise TypeError(f"save_scene_unit: field {k!r} is a 0-d array")
                start = rows.get(k, 0)
                parts.setdefault(k, []).append(v)
                rows[k] = start + len(v)
                fields.append([k, start, rows[k]])  # rows [start, stop) of array k
            else:
                fields.append([k, v])
        layout.append(fields)
    arrays = {f"a/{k}": np.concatenate(v) for k, v in parts.items()}
    _write(path, arrays, {"kind": "scenes", "records": layout})


def load_scene_unit(path: str | Path) -> list[dict[str, Any]]:
    """The records of a scene unit (`save_scene_unit`), fields in their written order."""
    arrays, meta = _read(path, "scenes")
    try:
        return [
            {f[0]: (arrays[f"a/{f[0]}"][f[1] : f[2]] if len(f) == 3 else f[1]) for f in fields}
            for fields in meta["records"]
        ]
    except (KeyError, TypeError, IndexError) as e:
        raise CacheError(f"{path}: a damaged scene unit ({type(e).__name__}: {e}); {_REDO}") from e


def legacy_units(work: str | Path) -> list[Path]:
    """Work units of the old pickle format under `work` (maps/, scenes/): never read, only reported."""
    return sorted(p for d in ("maps", "scenes") for p in (Path(work) / d).glob(f"*{LEGACY_SUFFIX}"))
