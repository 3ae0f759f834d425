"""LaneGraphDataset: the prepared scene shards as a litdata StreamingDataset of LaneGraphs.

    ds = LaneGraphDataset("data/carla/train", shuffle=True)
    g = ds[0]                      # LaneGraph named '<map>/<pose_id>' (ego frame, K = 20)
    rec = LaneGraphDataset("data/carla/train", as_graph=False)[0]   # the raw record (shards.py)

Distributed: litdata gives every rank (torch.distributed or the WORLD_SIZE / GLOBAL_RANK environment)
and every DataLoader worker its own chunks, so ranks read disjoint scenes. litdata forces
`drop_last=True` under DDP to keep ranks in step; pass `drop_last=False` to read every scene
(evaluation). Lane graphs do not collate into tensors: a DataModule passes a `collate_fn` (e.g.
`collate_graphs`, a list) and tokenizes / rasterizes in it.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from litdata import StreamingDataset

from topogpt.data.lane_graph import LaneGraph
from topogpt.data.shards import record_to_graph


class LaneGraphDataset(StreamingDataset):
    """Scenes of one prepared split (a litdata directory written by `topogpt.data.prepare`).

    Args:
        input_dir: the split directory, e.g. `data/carla/train` (local path or a litdata remote URL).
        as_graph: yield LaneGraph (default) or the record dict.
        transform: optional callable applied to what is yielded (graph or record).
        validate: re-run LaneGraph's checks on every graph (slower; shards are validated when written).
        shuffle, seed, drop_last, **kwargs: passed on to litdata's StreamingDataset.
    """

    def __init__(
        self,
        input_dir: str | Path,
        *,
        as_graph: bool = True,
        transform: Callable[[Any], Any] | None = None,
        validate: bool = False,
        shuffle: bool = False,
        seed: int = 42,
        drop_last: bool | None = None,
        **kwargs: Any,
    ) -> None:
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
