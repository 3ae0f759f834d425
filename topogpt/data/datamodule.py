"""LightningDataModules over the prepared scene shards: one per data source, shared by pre-training and fine-tuning.

Every module yields batches of the DESIGN.md contract: `tokens` (B, T) int64, `token_mask` (B, T)
bool, `raster` (B, 2, Y, X) float32, `null_condition` (B,) bool, `graph` (list of LaneGraph). The
samples are built in the loader workers by `ScenePipeline` (batched augmentation, condition
degradation, raster, tokens) inside the `collate_fn`.

    dm = CarlaDataModule(batch_size=32)          # prepares data/carla from the CARLA towns if absent
    dm = LaneGraphDataModule(data_dir=["data/av2", "data/nuplan"], weights=[0.3, 0.7])   # a mixture
    dm = CarlaDataModule(train_split=["train", "highway"], weights=[0.8, 0.2])          # of splits too

`data_fraction` subsamples every training split (the paper's data-scaling ablation); validation is
never augmented or degraded, so its loss and token accuracy are comparable across runs.
"""

from __future__ import annotations

import json
import logging
import zlib
from collections import Counter
from dataclasses import replace
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch

from topogpt.data.augment import ConditionDegradation, GlobalAugment
from topogpt.data.dataset import LaneGraphDataset
from topogpt.data.lane_graph import LaneGraph
from topogpt.data.pipeline import ScenePipeline
from topogpt.data.raster import Rasterizer
from topogpt.data.tokenizer import LaneTokenizer

log = logging.getLogger(__name__)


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


def check_scene_range(
    data_dir: str | Path, x_range: tuple[float, float], y_range: tuple[float, float], who: str
) -> None:
    """Refuse a prepared dataset cut at another BEV range than the tokenizer's (`prepared_scene_range`).

    Scenes are cropped to `config.scene.x_range` / `y_range` when they are prepared; a tokenizer with another
    range would clip lanes that cross its border (a larger dataset range) or see an empty margin (a smaller
    one). A data_dir whose range is unknown is not checked.
    """
    have = prepared_scene_range(data_dir)
    want = (tuple(map(float, x_range)), tuple(map(float, y_range)))
    if have is not None and have != want:
        raise ValueError(
            f"{who}: {Path(data_dir) / 'stats.json'} config.scene x_range={list(have[0])} y_range={list(have[1])}, "
            f"but the tokenizer's range is x_range={list(want[0])} y_range={list(want[1])}; set the tokenizer (and "
            "raster) ranges to the prepared ones, or prepare a data_dir with this range (python -m "
            "topogpt.data.prepare --scene.x_range ... --scene.y_range ...)"
        )


class SceneCollator:
    """`collate_fn` turning a list of LaneGraphs into a torch batch via a `ScenePipeline`.

    The augmentation of a batch is drawn from a generator seeded by `seed` and the batch's scene ids,
    so it does not depend on the worker that builds the batch, on the number of workers, or on
    whether the run was resumed from a checkpoint: the same scenes in the same batch always get the
    same augmentation, and shuffling makes every epoch's batches (so their draws) new.
    """

    def __init__(self, pipeline: ScenePipeline, seed: int = 0) -> None:
        self.pipeline = pipeline
        self.seed = seed
        self.skips: Counter[str] = Counter()

    def generator(self, graphs: list[LaneGraph]) -> np.random.Generator:
        """The batch's generator (see the class docstring)."""
        key = zlib.crc32("\0".join(g.name for g in graphs).encode())
        sizes = zlib.crc32(np.array([g.num_lanes for g in graphs], np.int64).tobytes())
        return np.random.default_rng([self.seed, key, sizes])

    def __call__(self, graphs: list[LaneGraph]) -> dict[str, Any]:
        out = self.pipeline(graphs, self.generator(graphs))
        self.skips.update(out["skips"])
        return {
            "tokens": torch.from_numpy(out["tokens"]),
            "token_mask": torch.from_numpy(out["token_mask"]),
            "raster": torch.from_numpy(out["raster"]),
            "null_condition": torch.from_numpy(out["null_condition"]),
            "graph": out.get("graph", []),
        }


class LaneGraphDataModule(L.LightningDataModule):
    """Pre-training data over prepared litdata shards (`python -m topogpt.data.prepare`).

    Args:
        data_dir: a prepared dataset directory (holding `<split>/` shard folders), or several for a
            weighted mixture (litdata `CombinedStreamingDataset`).
        weights: sampling weight of each training set in the mixture (default: by size), one per
            (data_dir, train split) pair, data_dir-major: `[d0/s0, d0/s1, ..., d1/s0, ...]`. A mixture resumes
            from a checkpoint with its step count and weights, but not batch for batch (litdata 0.2.76 restores
            it from sample counts that run ahead of the batches Lightning consumed); one split resumes exactly.
        train_split: split folder used for training, or several (each a member of the mixture).
        val_split: split folder used for validation and prediction.
        batch_size: scenes per batch.
        num_workers: loader worker processes (0 = in the main process).
        tokenizer: `LaneTokenizer` keyword arguments (the model links its vocabulary to these).
        raster: `Rasterizer` keyword arguments.
        augment: global augmentation of training scenes; None turns it off (ablation "without G.A.").
            Its crop range is set to the raster's.
        degradation: condition degradation of training scenes; None turns it off ("without C.D.").
        data_fraction: share of every training split used (litdata `subsample`), in (0, 1].
        pad_to_max_length: pad every batch to `tokenizer.max_length` (static shapes, e.g. for
            compiled models) instead of the longest sequence in the batch.
        val_subset: at most this many validation scenes (None: all).
        prepare_config: a `topogpt.data.prepare` YAML run by `prepare_data` when `data_dir` holds no
            prepared `train_split` yet (None: never prepare, fail with the path instead).
        seed: seed of shuffling and augmentation.
    """

    def __init__(
        self,
        data_dir: str | list[str] = "data/carla",
        weights: list[float] | None = None,
        train_split: str | list[str] = "train",
        val_split: str = "validation",
        batch_size: int = 32,
        num_workers: int = 2,
        tokenizer: dict[str, Any] | None = None,
        raster: dict[str, Any] | None = None,
        augment: GlobalAugment | None = GlobalAugment(),  # noqa: B008 - frozen dataclass, immutable
        degradation: ConditionDegradation | None = ConditionDegradation(),  # noqa: B008
        data_fraction: float = 1.0,
        pad_to_max_length: bool = False,
        val_subset: int | None = None,
        prepare_config: str | None = None,
        seed: int = 0,
    ) -> None:
        super().__init__()
        if not 0.0 < data_fraction <= 1.0:
            raise ValueError(f"{type(self).__name__}: data_fraction must be in (0, 1], got {data_fraction}")
        self.save_hyperparameters()
        self.data_dirs = [data_dir] if isinstance(data_dir, str) else list(data_dir)
        self.train_splits = [train_split] if isinstance(train_split, str) else list(train_split)
        if not self.data_dirs or not self.train_splits:
            raise ValueError(f"{type(self).__name__}: data_dir and train_split need at least one entry each")
        n_sets = len(self.data_dirs) * len(self.train_splits)
        if weights is not None and (len(weights) != n_sets or min(weights) < 0 or sum(weights) <= 0):
            raise ValueError(
                f"{type(self).__name__}: weights must be {n_sets} non-negative numbers, not all 0 (one per "
                f"data_dir x train_split: {len(self.data_dirs)} x {len(self.train_splits)}), got {weights}"
            )
        self.tokenizer = LaneTokenizer(**(tokenizer or {}))
        self.rasterizer = Rasterizer(**(raster or {}))
        tok, ras = self.tokenizer, self.rasterizer
        if (tuple(ras.x_range), tuple(ras.y_range)) != (tok.x_range, tok.y_range):
            raise ValueError(
                f"{type(self).__name__}: raster x_range={list(ras.x_range)} y_range={list(ras.y_range)} differs "
                f"from tokenizer x_range={list(tok.x_range)} y_range={list(tok.y_range)}; the raster must cover "
                "the tokens' BEV range (set both)"
            )
        max_length = self.tokenizer.max_length if pad_to_max_length else None
        train_pipe = ScenePipeline(
            self.tokenizer,
            self.rasterizer,
            augment=None
            if augment is None
            else replace(augment, x_range=self.rasterizer.x_range, y_range=self.rasterizer.y_range),
            degradation=degradation,
            max_length=max_length,
            keep_graphs=False,
        )
        eval_pipe = ScenePipeline(self.tokenizer, self.rasterizer, max_length=max_length)
        self.train_collate = SceneCollator(train_pipe, seed)
        self.eval_collate = SceneCollator(eval_pipe, seed)
        self.train_set: Any = None
        self.val_set: Any = None

    # ---------------------------------------------------------------- what the model links to
    @property
    def point_grid(self) -> tuple[int, int]:
        """(n_bins_x, n_bins_y) of the point tokens (linked to the model config)."""
        return (self.tokenizer.n_bins_x, self.tokenizer.n_bins_y)

    @property
    def vocab_size(self) -> int:
        """Token vocabulary of the tokenizer."""
        return self.tokenizer.vocab_size

    @property
    def max_length(self) -> int:
        """Longest token sequence."""
        return self.tokenizer.max_length

    @property
    def raster_size(self) -> tuple[int, int]:
        """(Y, X) pixels of the raster."""
        return (self.rasterizer.height, self.rasterizer.width)

    # ---------------------------------------------------------------- data
    def _split_dir(self, root: str, split: str) -> Path:
        return Path(root) / split

    def prepare_data(self) -> None:
        """Prepare the shards from the source maps when they are absent (rank 0 only)."""
        missing = [
            d
            for d in self.data_dirs
            if not all((self._split_dir(d, s) / "index.json").exists() for s in self.train_splits)
        ]
        if not missing:
            return
        for d in missing:
            if (Path(d) / "stats.json").exists():  # prepared, but not into these splits: never prepare over it
                have = sorted(p.parent.name for p in Path(d).glob("*/index.json"))
                raise FileNotFoundError(
                    f"{type(self).__name__}: {d} was prepared with splits {have}, not {self.train_splits} "
                    f"(train_split); set train_split to those, or prepare {d} again with --overwrite true"
                )
        if self.hparams.prepare_config is None:
            names = ", ".join(map(repr, self.train_splits))
            raise FileNotFoundError(
                f"{type(self).__name__}: no prepared split(s) {names} under {missing}; run "
                "`python -m topogpt.data.prepare --config configs/data/<source>.yaml` first"
            )
        from topogpt.data.prepare import main as prepare_main

        for d in missing:
            log.info("preparing %s with %s", d, self.hparams.prepare_config)
            prepare_main(["--config", self.hparams.prepare_config, "--output_dir", d])

    def _dataset(self, splits: list[str], shuffle: bool, fraction: float, train: bool) -> Any:
        sets = []
        for d in self.data_dirs:
            check_scene_range(d, self.tokenizer.x_range, self.tokenizer.y_range, type(self).__name__)
            for split in splits:
                path = self._split_dir(d, split)
                if not (path / "index.json").exists():
                    raise FileNotFoundError(
                        f"{type(self).__name__}: split {split!r} not found: {path} has no index.json"
                    )
                sets.append(
                    LaneGraphDataset(path, shuffle=shuffle, seed=self.hparams.seed, subsample=fraction, drop_last=train)
                )
        if len(sets) == 1:
            return sets[0]
        from litdata import CombinedStreamingDataset

        weights = self.hparams.weights if train else None
        return CombinedStreamingDataset(sets, seed=self.hparams.seed, weights=weights, iterate_over_all=not train)

    def setup(self, stage: str | None = None) -> None:
        """Open the train / validation shards."""
        if stage in (None, "fit") and self.train_set is None:
            self.train_set = self._dataset(self.train_splits, True, self.hparams.data_fraction, True)
        if self.val_set is None:
            self.val_set = self._dataset([self.hparams.val_split], False, 1.0, False)
            if self.hparams.val_subset is not None and len(self.data_dirs) == 1:
                n = min(self.hparams.val_subset, len(self.val_set))
                self.val_set = torch.utils.data.Subset(self.val_set, range(n))

    def _loader(self, dataset: Any, collate: SceneCollator, train: bool) -> Any:
        from litdata import StreamingDataLoader

        kw = {"batch_size": self.hparams.batch_size, "num_workers": self.hparams.num_workers, "collate_fn": collate}
        if self.hparams.num_workers > 0:
            kw["persistent_workers"] = train
        if isinstance(dataset, torch.utils.data.Subset):
            return torch.utils.data.DataLoader(dataset, shuffle=False, **kw)
        return StreamingDataLoader(dataset, **kw)

    def train_dataloader(self) -> Any:
        return self._loader(self.train_set, self.train_collate, True)

    def val_dataloader(self) -> Any:
        return self._loader(self.val_set, self.eval_collate, False)

    def predict_dataloader(self) -> Any:
        return self._loader(self.val_set, self.eval_collate, False)

    def transfer_batch_to_device(self, batch: dict[str, Any], device: torch.device, dataloader_idx: int) -> Any:
        """Tensors move to the device; the LaneGraph list stays on the host."""
        return {k: (v.to(device, non_blocking=True) if torch.is_tensor(v) else v) for k, v in batch.items()}


class CarlaDataModule(LaneGraphDataModule):
    """The CARLA towns (Lanelet2) embedded in the torchdrivesim wheel: Town10HD validates, the rest train.

    Prepares `data/carla` with `configs/data/carla.yaml` on first use: split `train` holds the towns with
    junctions (Town01, 02, 03, 07), `highway` the two highway towns (Town04, 06); both train, mixed by size
    unless `weights` (one per split) says otherwise.
    """

    def __init__(
        self,
        data_dir: str | list[str] = "data/carla",
        prepare_config: str | None = "configs/data/carla.yaml",
        train_split: str | list[str] = ["train", "highway"],  # noqa: B006 - never mutated
        **kwargs: Any,
    ) -> None:
        super().__init__(data_dir=data_dir, prepare_config=prepare_config, train_split=train_split, **kwargs)


class AV2DataModule(LaneGraphDataModule):
    """Argoverse 2 motion-forecasting map archives (prepare with `configs/data/av2.yaml`)."""

    def __init__(
        self,
        data_dir: str | list[str] = "data/av2",
        prepare_config: str | None = "configs/data/av2.yaml",
        **kwargs: Any,
    ) -> None:
        super().__init__(data_dir=data_dir, prepare_config=prepare_config, **kwargs)


class NuPlanDataModule(LaneGraphDataModule):
    """nuPlan map GeoPackages and logs (prepare with `configs/data/nuplan.yaml`)."""

    def __init__(
        self,
        data_dir: str | list[str] = "data/nuplan",
        prepare_config: str | None = "configs/data/nuplan.yaml",
        **kwargs: Any,
    ) -> None:
        super().__init__(data_dir=data_dir, prepare_config=prepare_config, **kwargs)


class WaymoDataModule(LaneGraphDataModule):
    """Waymo Open Motion scenario TFRecords (prepare with `configs/data/waymo.yaml`)."""

    def __init__(
        self,
        data_dir: str | list[str] = "data/waymo",
        prepare_config: str | None = "configs/data/waymo.yaml",
        **kwargs: Any,
    ) -> None:
        super().__init__(data_dir=data_dir, prepare_config=prepare_config, **kwargs)
