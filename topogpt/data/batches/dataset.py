"""LaneGraphDataset: the prepared scene shards as a litdata StreamingDataset of LaneGraphs.

    ds = LaneGraphDataset("data/carla/train", shuffle=True)
    g = ds[0]                      # LaneGraph named '<map>/<pose_id>' (ego frame, K = 20)
    rec = LaneGraphDataset("data/carla/train", as_graph=False)[0]   # the raw record (shards.py)

A split opened with the `bev` it will be read for is checked against the box its scenes were cut to (the
`config.scene` of the dataset's `stats.json`, one folder up): a dataset prepared at another BEV range is
refused by name, rather than clipped or padded silently.

Damaged shards are refused by name too: opening a local split compares every chunk file with its entry in the
split's `index.json` (it must exist and, uncompressed, be `chunk_bytes` long; a stat per chunk, no data read), so
a chunk truncated by a full disk or an interrupted copy fails at once (`ShardError`), not as litdata's "hung or
crashed download" some steps into training; a read that still fails names its chunk. Either way the fix is to
prepare the dataset again (`python -m topogpt.data.maps.prepare ... --overwrite true`). A chunk of the right size
whose contents are damaged is named by litdata when the split is iterated, and gets the same advice.

Reading a split never runs code from it: litdata deserialises every field with the serializer that `index.json`
declares (`config.data_format`), `pickle` included, and its pytree spec (`config.data_spec`) can name a module to
import. A split is read only when it declares the serializers of our own shards (`SHARD_SERIALIZERS`: numpy
arrays, strings, integers) and the flat record dict of shards.py; anything else is a `ShardError` naming index.json
and the field, raised before a chunk is opened (for a remote split, once litdata has fetched its index.json).

Distributed: litdata gives every rank (torch.distributed or the WORLD_SIZE / GLOBAL_RANK environment)
and every DataLoader worker its own chunks, so ranks read disjoint scenes. litdata forces
`drop_last=True` under DDP to keep ranks in step; pass `drop_last=False` to read every scene
(evaluation). Lane graphs do not collate into tensors: a DataModule passes a `collate_fn` (e.g.
`collate_graphs`, a list) and tokenizes / rasterizes in it.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

from litdata import StreamingDataset

from topogpt.data.maps.shards import record_to_graph
from topogpt.data.scene.bev import BEVGrid
from topogpt.data.scene.lane_graph import LaneGraph


def prepared_scene_config(data_dir: str | Path) -> dict[str, Any] | None:
    """The scene retrieval settings a dataset was prepared with (its stats.json `config.scene`), or None.

    None for a data_dir without stats.json (prepared by hand) or with an older one that lacks the prepare config.
    """
    stats = Path(data_dir) / "stats.json"
    if not stats.exists():
        return None
    try:
        scene = json.loads(stats.read_text())["config"]["scene"]
    except (KeyError, TypeError, ValueError):
        return None
    return scene if isinstance(scene, dict) else None


def prepared_scene_range(data_dir: str | Path) -> tuple[tuple[float, float], tuple[float, float]] | None:
    """(x_range, y_range) a prepared dataset's scenes were cut at (`prepared_scene_config`), or None."""
    scene = prepared_scene_config(data_dir)
    try:
        return tuple(map(float, scene["x_range"])), tuple(map(float, scene["y_range"]))
    except (KeyError, TypeError, ValueError):
        return None


def check_scene_range(data_dir: str | Path, bev: BEVGrid, who: str) -> None:
    """Refuse a prepared dataset cut at another BEV box than `bev` (`prepared_scene_range`).

    Scenes are cropped to `config.scene.x_range` / `y_range` when they are prepared; a model with another box
    would clip lanes that cross its border (a larger dataset box) or see an empty margin (a smaller one). A
    data_dir whose range is unknown is not checked.
    """
    have = prepared_scene_range(data_dir)
    if have is not None and have != (bev.x_range, bev.y_range):
        raise ValueError(
            f"{who}: {Path(data_dir) / 'stats.json'} config.scene x_range={list(have[0])} y_range={list(have[1])}, "
            f"but the BEV grid is x_range={list(bev.x_range)} y_range={list(bev.y_range)}; set the bev box to the "
            "prepared one, or prepare a data_dir with this box (python -m topogpt.data.maps.prepare --config ... "
            "--scene.bev.x_range ... --scene.bev.y_range ...)"
        )


class ShardError(RuntimeError):
    """A prepared split whose shards are missing, truncated or unreadable; the message names the file."""


def _prepare(data_dir: str | Path) -> str:
    return f"python -m topogpt.data.maps.prepare --config <its prepare config> --output_dir {data_dir}"


def _reprepare(data_dir: str | Path) -> str:
    return f"prepare the dataset again: {_prepare(data_dir)} --overwrite true"


def require_prepared(splits: list[str | Path], where: str, how: str) -> None:
    """Refuse local split folders that hold no `index.json` (never prepared), all named in one message.

    Args:
        splits: the split folders; remote ones (a `://` URL) are litdata's to check.
        where: what the message starts with (who reads them).
        how: what the message ends with: how to prepare them.
    """
    missing = [str(s) for s in splits if "://" not in str(s) and not (Path(s) / "index.json").is_file()]
    if missing:
        raise FileNotFoundError(f"{where}: no prepared split at {', '.join(missing)} (index.json missing). {how}")


def check_chunks(input_dir: str | Path) -> None:
    """Refuse a local split whose chunk files are missing or not the size its `index.json` records.

    Only sizes are compared (a stat per chunk): a compressed chunk only has to exist, and a remote split, or a
    directory without index.json (`require_prepared` refuses it first), is not checked.

    Raises:
        ShardError: naming the chunk (or index.json), its size and the expected one, and how to re-prepare.
    """
    split = Path(input_dir)
    index = split / "index.json"
    if "://" in str(input_dir) or not index.is_file():
        return
    try:
        meta = json.loads(index.read_text())
        chunks = list(meta["chunks"])
        compressed = bool((meta.get("config") or {}).get("compression"))
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ShardError(
            f"{index}: not a readable litdata index ({type(e).__name__}: {e}); {_reprepare(split.parent)}"
        ) from e
    for chunk in chunks:
        path = split / str(chunk.get("filename"))
        if not path.is_file():
            raise ShardError(f"{path}: chunk missing (listed in {index}); {_reprepare(split.parent)}")
        want = chunk.get("chunk_bytes")
        if not compressed and isinstance(want, int) and path.stat().st_size != want:
            raise ShardError(
                f"{path}: chunk is {path.stat().st_size} bytes but {index} says {want} (truncated or damaged); "
                f"{_reprepare(split.parent)}"
            )


#: The litdata serializers our shard writer uses (shards.py records hold numpy arrays, strings and integers), as
#: index.json's `config.data_format` names them; `no_header_numpy:<i>` also names a dtype, which must be numeric.
SHARD_SERIALIZERS = ("numpy", "no_header_numpy", "str", "int")
_LEAF_SPEC = {"type": None, "context": None, "children_spec": []}


def _refuse(index: Path, field: str, what: str) -> ShardError:
    return ShardError(
        f"{index}: {field} {what}; refused: litdata would deserialise the split with it, and a split written by "
        f"topogpt.data.maps.prepare declares only the serializers {list(SHARD_SERIALIZERS)} of a flat record "
        "dict (a 'pickle' one runs whatever code its chunks hold). Read only splits you prepared yourself"
    )


def _check_data_format(index: Path, fmts: Any) -> None:
    if not isinstance(fmts, list):
        raise _refuse(index, "config.data_format", f"is {type(fmts).__name__} {fmts!r}, not a list of serializers")
    for i, fmt in enumerate(fmts):
        name, _, sub = fmt.partition(":") if isinstance(fmt, str) else (None, "", "")
        if name not in SHARD_SERIALIZERS:
            raise _refuse(index, f"config.data_format[{i}]", f"is {fmt!r}, not a serializer of our shards")
        if name == "no_header_numpy":
            from litdata.constants import _NUMPY_DTYPES_MAPPING

            dtype = _NUMPY_DTYPES_MAPPING.get(int(sub)) if sub.isdigit() else None
            if dtype is None or dtype.kind not in "biuf":
                raise _refuse(index, f"config.data_format[{i}]", f"is {fmt!r}, not a numeric array")


def _check_data_spec(index: Path, spec: Any, n_fields: int) -> None:
    try:
        protocol, root = json.loads(spec)
        flat = (
            protocol == 1
            and root["type"] == "builtins.dict"
            and all(isinstance(k, str) for k in json.loads(root["context"]))
            and root["children_spec"] == [_LEAF_SPEC] * n_fields
        )
    except (TypeError, ValueError, KeyError):
        flat = False
    if not flat:
        raise _refuse(index, "config.data_spec", f"is {str(spec)[:120]!r}, not the spec of a flat dict of fields")


def check_serializers(index: str | Path) -> None:
    """Refuse a split whose `index.json` declares what our shard writer never writes (see the module docstring).

    Checks `config.data_format` (each a serializer of `SHARD_SERIALIZERS`), `config.data_spec` (a flat dict, one
    leaf per field) and `config.item_loader` (litdata's PyTreeLoader).

    Raises:
        ShardError: naming index.json and the field, e.g. `config.data_format[2] is 'pickle'`.
    """
    index = Path(index)
    try:
        config = json.loads(index.read_text())["config"]
        fmts, spec = config["data_format"], config["data_spec"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ShardError(f"{index}: not a readable litdata index ({type(e).__name__}: {e})") from e
    _check_data_format(index, fmts)
    if spec is not None:
        _check_data_spec(index, spec, len(fmts))
    if config.get("item_loader", "PyTreeLoader") != "PyTreeLoader":
        raise _refuse(index, "config.item_loader", f"is {config.get('item_loader')!r}, not PyTreeLoader")


class LaneGraphDataset(StreamingDataset):
    """Scenes of one prepared split (a litdata directory written by `topogpt.data.maps.prepare`).

    Args:
        input_dir: the split directory, e.g. `data/carla/train` (local path or a litdata remote URL).
        as_graph: yield LaneGraph (default) or the record dict.
        transform: optional callable applied to what is yielded (graph or record).
        validate: re-run LaneGraph's checks on every graph (slower; shards are validated when written).
        bev: the BEV grid the scenes will be read for; the dataset must have been cut to its box (see above).
        shuffle, seed, drop_last, **kwargs: passed on to litdata's StreamingDataset.

    Raises:
        ShardError: damaged chunks, or an index.json declaring serializers our shards never use (see above).
    """

    def __init__(
        self,
        input_dir: str | Path,
        *,
        as_graph: bool = True,
        transform: Callable[[Any], Any] | None = None,
        validate: bool = False,
        bev: BEVGrid | None = None,
        shuffle: bool = False,
        seed: int = 42,
        drop_last: bool | None = None,
        **kwargs: Any,
    ) -> None:
        if bev is not None:
            check_scene_range(Path(input_dir).parent, bev, type(self).__name__)
        require_prepared(
            [input_dir], type(self).__name__, f"Prepare the dataset first: {_prepare(Path(input_dir).parent)}"
        )
        check_chunks(input_dir)
        remote = "://" in str(input_dir)
        if not remote and (Path(input_dir) / "index.json").is_file():
            check_serializers(Path(input_dir) / "index.json")
        super().__init__(input_dir=str(input_dir), shuffle=shuffle, seed=seed, drop_last=drop_last, **kwargs)
        if remote and self.input_dir.path and (Path(self.input_dir.path) / "index.json").is_file():
            check_serializers(Path(self.input_dir.path) / "index.json")  # litdata's local copy, nothing read yet
        self.as_graph = as_graph
        self.graph_transform = transform
        self.validate = validate

    def __iter__(self) -> Any:
        # litdata opens (memory-maps) the first chunks here; a damaged one fails here, named by litdata
        try:
            return super().__iter__()
        except Exception as e:
            split = Path(self.input_dir.path or "")
            if not split.is_dir():
                raise
            check_chunks(split)  # sizes first: names the truncated chunk
            raise ShardError(
                f"{split}: opening its chunks failed ({type(e).__name__}: {e}); if a chunk is damaged, "
                f"{_reprepare(split.parent)}"
            ) from e

    def __getitem__(self, index: Any) -> LaneGraph | dict[str, Any]:
        try:
            rec = super().__getitem__(index)
        except IndexError:
            raise
        except Exception as e:
            chunk = self._chunk_file(index)
            if chunk is None:
                raise
            check_chunks(Path(chunk).parent)  # a chunk damaged since the split was opened: say how
            raise ShardError(
                f"{chunk}: reading a scene from this chunk failed ({type(e).__name__}: {str(e).split('. ')[0][:200]}); "
                f"if the file is damaged, {_reprepare(Path(chunk).parent.parent)}"
            ) from e
        out = record_to_graph(rec, validate=self.validate) if self.as_graph else rec
        return self.graph_transform(out) if self.graph_transform is not None else out

    def _chunk_file(self, index: Any) -> str | None:
        """The chunk file holding sample `index` (an int or litdata's ChunkedIndex), or None when not known."""
        try:
            if isinstance(index, int):
                index = self.cache._get_chunk_index_from_index(index)[1]  # (index, chunk_index)
            else:
                index = index.chunk_index
            return str(Path(self.input_dir.path) / self.subsampled_files[index])
        except Exception:  # noqa: BLE001 - only for the message
            return None


def collate_graphs(batch: list[Any]) -> list[Any]:
    """DataLoader collate_fn that keeps LaneGraphs (or records) as a list."""
    return list(batch)
