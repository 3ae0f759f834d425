"""LaneGraphDataset: the prepared scene shards as a litdata StreamingDataset of LaneGraphs.

    ds = LaneGraphDataset("data/carla/train", shuffle=True)
    g = ds[0]                      # LaneGraph named '<map>/<pose_id>' (ego frame, K = 20)
    rec = LaneGraphDataset("data/carla/train", as_graph=False)[0]   # the raw record (shards.py)

A split opened with the `bev` it will be read for is checked against the box its scenes were cut to (the
`config.scene` of the dataset's `stats.json`, one folder up): a dataset prepared at another BEV range is
refused by name, rather than clipped or padded silently.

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

from topogpt.data.bev import BEVGrid
from topogpt.data.lane_graph import LaneGraph
from topogpt.data.shards import record_to_graph


def prepared_scene_range(data_dir: str | Path) -> tuple[tuple[float, float], tuple[float, float]] | None:
    """(x_range, y_range) a prepared dataset's scenes were cut at (its stats.json `config.scene`), or None.

    None for a data_dir without stats.json (prepared by hand) or with an older one that lacks the prepare config.
    """
    stats = Path(data_dir) / "stats.json"
    if not stats.exists():
        return None
    try:
        scene = json.loads(stats.read_text())["config"]["scene"]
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
            "prepared one, or prepare a data_dir with this box (python -m topogpt.data.prepare --config ... "
            "--scene.x_range ... --scene.y_range ...)"
        )


class LaneGraphDataset(StreamingDataset):
    """Scenes of one prepared split (a litdata directory written by `topogpt.data.prepare`).

    Args:
        input_dir: the split directory, e.g. `data/carla/train` (local path or a litdata remote URL).
        as_graph: yield LaneGraph (default) or the record dict.
        transform: optional callable applied to what is yielded (graph or record).
        validate: re-run LaneGraph's checks on every graph (slower; shards are validated when written).
        bev: the BEV grid the scenes will be read for; the dataset must have been cut to its box (see above).
        shuffle, seed, drop_last, **kwargs: passed on to litdata's StreamingDataset.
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
        super().__init__(input_dir=str(input_dir), shuffle=shuffle, seed=seed, drop_last=drop_last, **kwargs)
        self.as_graph = as_graph
        self.graph_transform = transform
        self.validate = validate

    def __getitem__(self, index: Any) -> LaneGraph | dict[str, Any]:
        rec = super().__getitem__(index)
        out = record_to_graph(rec, validate=self.validate) if self.as_graph else rec
        return self.graph_transform(out) if self.graph_transform is not None else out


def collate_graphs(batch: list[Any]) -> list[Any]:
    """DataLoader collate_fn that keeps LaneGraphs (or records) as a list."""
    return list(batch)
