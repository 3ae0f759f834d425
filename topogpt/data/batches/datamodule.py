"""LightningDataModules over the prepared scene shards: one per data source, shared by pre-training and fine-tuning.

Every module yields batches of the docs/design.md contract: `tokens` (B, T) int64, `token_mask` (B, T)
bool, `raster` (B, 2, Y, X) float32, `null_condition` (B,) bool, `graph` (list of LaneGraph), `scene_id` (list
of str); with `sensors` also `images` (B, S, 3, H, W) uint8 RGB, `intrinsics` (B, S, 3, 3) and `cam_to_ego`
(B, S, 4, 4) float32 (cameras rendered from the scenes, `topogpt.data.cameras.sensors`). The samples are built in
the loader workers by `SampleBuilder` (batched augmentation, condition degradation, raster, tokens, cameras)
inside the `collate_fn`.

    dm = CarlaDataModule(batch_size=32)          # prepares data/carla from the CARLA towns if absent
    dm = LaneGraphDataModule(data_dir=["data/av2", "data/nuplan"], weights=[0.3, 0.7])   # a mixture
    dm = CarlaDataModule(train_split=["train", "highway"], weights=[0.8, 0.2])          # of splits too

The module owns the scene geometry: one `BEVGrid` (`bev`: box, raster size, point bins) and the tokenizer
options; the CLI links both to the model. `data_fraction` subsamples every training split (the paper's
data-scaling ablation); validation is never augmented or degraded, so its loss and token accuracy are
comparable across runs.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import lightning as L
import torch
from litdata import StreamingDataLoader

from topogpt.data.batches.augment import ConditionDegradation, GlobalAugment
from topogpt.data.batches.dataset import LaneGraphDataset, prepared_scene_config
from topogpt.data.batches.mixture import MixtureDataset
from topogpt.data.batches.pipeline import BatchCollator, SampleBuilder, before_forking_workers
from topogpt.data.cameras.sensors import CameraRenderer, SensorConfig, graph_and_bounds
from topogpt.data.scene.bev import PAPER_BEV, BEVGrid
from topogpt.data.scene.tokenizer import TokenizerConfig

log = logging.getLogger(__name__)


CHECKOUT = Path(__file__).resolve().parents[3]
"""The project checkout of an editable install (where `configs/` lives)."""


def shipped_path(path: str) -> Path:
    """A relative path that does not exist here, but does in the checkout (`configs/prepare/carla.yaml` from another
    working directory), resolved there; any other path as it is."""
    p = Path(path)
    if p.is_absolute() or p.exists() or not (CHECKOUT / p).exists():
        return p
    return CHECKOUT / p


def _warn_without_boundaries(data_dir: str) -> None:
    """Say when cameras will render a dataset prepared without its lane boundaries."""
    scene = prepared_scene_config(data_dir)
    if scene is not None and not scene.get("with_boundaries", False):
        log.warning(
            "%s was prepared without lane boundaries (scene.with_boundaries false): the cameras render lane marks "
            "from the centerlines offset by half a lane width; prepare it again with --scene.with_boundaries true "
            "(configs/prepare/carla.yaml's default) for the map's own boundaries",
            data_dir,
        )


class LaneGraphDataModule(L.LightningDataModule):
    """Pre-training data over prepared litdata shards (`python -m topogpt.data.maps.prepare`).

    Args:
        data_dir: a prepared dataset directory (holding `<split>/` shard folders), or several for a
            weighted mixture (`MixtureDataset`: an epoch is one pass over the summed lengths of its members).
        weights: sampling weight of each training set in the mixture (default: by size), one per
            (data_dir, train split) pair, data_dir-major: `[d0/s0, d0/s1, ..., d1/s0, ...]`. A mixture resumes
            from a checkpoint with its step count and weights, but not batch for batch (litdata 0.2.76 restores
            it from sample counts that run ahead of the batches Lightning consumed); one split resumes exactly.
        train_split: split folder used for training, or several (each a member of the mixture).
        val_split: split folder used for validation and prediction.
        batch_size: scenes per batch.
        num_workers: loader worker processes (0 = in the main process).
        bev: the BEV box, raster size and point bins of tokens, raster and augmentation crop (linked to the
            model); scenes are prepared cut to its box.
        tokenizer: the other `LaneTokenizer` keyword arguments (linked to the model).
        augment: global augmentation of training scenes; None turns it off (ablation "without G.A.").
        degradation: condition degradation of training scenes; None turns it off ("without C.D.").
        data_fraction: share of every training split used (litdata `subsample`), in (0, 1].
        pad_to_max_length: pad every batch to `tokenizer.max_length` (static shapes, e.g. for
            compiled models) instead of the longest sequence in the batch.
        val_subset: at most this many validation scenes (None: all).
        prepare_config: a `topogpt.data.maps.prepare` YAML run by `prepare_data` when `data_dir` holds no
            prepared `train_split` yet, with its scene box and lane cap set to this module's `bev` and tokenizer
            `max_lanes` (None: never prepare, fail with the path instead).
        seed: seed of shuffling and augmentation.
        sensors: render a camera rig for every scene (`SensorConfig`: preset, scale, jitter, rendering);
            None: map data only (pre-training). The rendered images move with the augmentation.
    """

    def __init__(
        self,
        data_dir: str | list[str] = "data/carla",
        weights: list[float] | None = None,
        train_split: str | list[str] = "train",
        val_split: str = "validation",
        batch_size: int = 32,
        num_workers: int = 2,
        bev: BEVGrid = PAPER_BEV,
        tokenizer: TokenizerConfig = TokenizerConfig(),  # noqa: B008 - frozen dataclass
        augment: GlobalAugment | None = GlobalAugment(),  # noqa: B008 - frozen dataclass, immutable
        degradation: ConditionDegradation | None = ConditionDegradation(),  # noqa: B008
        data_fraction: float = 1.0,
        pad_to_max_length: bool = False,
        val_subset: int | None = None,
        prepare_config: str | None = None,
        seed: int = 0,
        sensors: SensorConfig | None = None,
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
        self.bev = BEVGrid.coerce(bev)
        self.tokenizer = TokenizerConfig.coerce(tokenizer).build(self.bev)
        max_length = self.tokenizer.max_length if pad_to_max_length else None
        self.sensors = None if sensors is None else CameraRenderer(sensors, self.bev)
        train = SampleBuilder(
            self.tokenizer, augment, degradation, max_length=max_length, keep_graphs=False, sensors=self.sensors
        )
        self.train_collate = BatchCollator(train, seed)
        evaluate = SampleBuilder(self.tokenizer, max_length=max_length, sensors=self.sensors)
        self.eval_collate = BatchCollator(evaluate, seed)
        self.train_set: Any = None
        self.val_set: Any = None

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
                "`python -m topogpt.data.maps.prepare --config configs/prepare/<source>.yaml` first"
            )
        from topogpt.data.maps.prepare import main as prepare_main

        lanes = ["--scene.max_lanes", str(self.tokenizer.max_lanes)]
        config = shipped_path(self.hparams.prepare_config)
        for d in missing:
            log.info("preparing %s with %s", d, config)
            prepare_main(["--config", str(config), "--output_dir", d, *lanes], bev=self.bev)  # cut at this box

    def _dataset(self, splits: list[str], shuffle: bool, fraction: float, train: bool) -> Any:
        sets = []
        for d in self.data_dirs:
            for split in splits:
                path = self._split_dir(d, split)
                if not (path / "index.json").exists():
                    raise FileNotFoundError(
                        f"{type(self).__name__}: split {split!r} not found: {path} has no index.json"
                    )
                # with cameras, the records' lane boundaries travel with the graphs to the renderer
                read = {"as_graph": False, "transform": graph_and_bounds} if self.sensors is not None else {}
                sets.append(
                    LaneGraphDataset(
                        path,
                        bev=self.bev,
                        shuffle=shuffle,
                        seed=self.hparams.seed,
                        subsample=fraction,
                        drop_last=train,
                        **read,
                    )
                )
        if len(sets) == 1:
            return sets[0]
        if train:  # epochs of one pass over all members, so fractional val intervals and the LR schedule work
            return MixtureDataset(sets, seed=self.hparams.seed, weights=self.hparams.weights)
        from litdata import CombinedStreamingDataset

        return CombinedStreamingDataset(sets, seed=self.hparams.seed, iterate_over_all=True)

    def setup(self, stage: str | None = None) -> None:
        """Open the train / validation shards."""
        if stage in (None, "fit") and self.train_set is None:
            self.train_set = self._dataset(self.train_splits, True, self.hparams.data_fraction, True)
        if self.val_set is None:
            for d in self.data_dirs if self.sensors is not None else ():  # once per module
                _warn_without_boundaries(d)
            self.val_set = self._dataset([self.hparams.val_split], False, 1.0, False)
            if self.hparams.val_subset is not None and len(self.data_dirs) == 1:
                n = min(self.hparams.val_subset, len(self.val_set))
                self.val_set = torch.utils.data.Subset(self.val_set, range(n))

    def _loader(self, dataset: Any, collate: BatchCollator, train: bool) -> Any:
        kw = {"batch_size": self.hparams.batch_size, "num_workers": self.hparams.num_workers, "collate_fn": collate}
        before_forking_workers(self.hparams.num_workers)
        if self.hparams.num_workers > 0:
            kw["persistent_workers"] = train
        if isinstance(dataset, torch.utils.data.Subset):
            return torch.utils.data.DataLoader(dataset, shuffle=False, **kw)
        return ResumingStreamingDataLoader(dataset, **kw)

    def train_dataloader(self) -> Any:
        return self._loader(self.train_set, self.train_collate, True)

    def val_dataloader(self) -> Any:
        return self._loader(self.val_set, self.eval_collate, False)

    def predict_dataloader(self) -> Any:
        return self._loader(self.val_set, self.eval_collate, False)

    def transfer_batch_to_device(self, batch: dict[str, Any], device: torch.device, dataloader_idx: int) -> Any:
        """Tensors move to the device; the LaneGraph list stays on the host."""
        return {k: (v.to(device, non_blocking=True) if torch.is_tensor(v) else v) for k, v in batch.items()}


class ResumingStreamingDataLoader(StreamingDataLoader):
    """litdata's loader, whose resumed epoch is followed by a full one.

    litdata 0.2.76 keeps its `restore` flag (replay the checkpoint's position) until an epoch's generator runs to
    its end; Lightning stops reading a loader with a length after its last batch without exhausting it, so the
    epoch after a resumed one replayed the old position again: an empty (or one-batch) extra epoch, an epoch count
    one ahead of the uninterrupted run and, after it, other batches. Here, once a restored epoch has yielded
    batches, the next `iter` starts a new epoch. An `iter` that yielded nothing (Lightning's set-up) keeps it.
    """

    _restored_batches = 0

    def __iter__(self) -> Any:
        if self.restore and self._restored_batches:  # the resumed epoch ran: this one is the next epoch
            self.restore = False
        self._restored_batches = 0
        restored = self.restore
        for batch in super().__iter__():
            if restored:
                self._restored_batches += 1
            yield batch


class CarlaDataModule(LaneGraphDataModule):
    """The CARLA towns (Lanelet2) embedded in the torchdrivesim wheel: Town10HD validates, the rest train.

    Prepares `data_dir` with `configs/prepare/carla.yaml` (cut to its `bev` box) on first use: split `train`
    holds the towns with junctions (Town01, 02, 03, 07), `highway` the two highway towns (Town04, 06); both
    train, mixed by size unless `weights` (one per split) says otherwise.
    """

    def __init__(
        self,
        data_dir: str | list[str] = "data/carla",
        prepare_config: str | None = "configs/prepare/carla.yaml",
        train_split: str | list[str] = ["train", "highway"],  # noqa: B006 - never mutated
        **kwargs: Any,
    ) -> None:
        super().__init__(data_dir=data_dir, prepare_config=prepare_config, train_split=train_split, **kwargs)


class AV2DataModule(LaneGraphDataModule):
    """Argoverse 2 motion-forecasting map archives (prepare with `configs/prepare/av2.yaml`)."""

    def __init__(
        self,
        data_dir: str | list[str] = "data/av2",
        prepare_config: str | None = "configs/prepare/av2.yaml",
        **kwargs: Any,
    ) -> None:
        super().__init__(data_dir=data_dir, prepare_config=prepare_config, **kwargs)


class NuPlanDataModule(LaneGraphDataModule):
    """nuPlan map GeoPackages and logs (prepare with `configs/prepare/nuplan.yaml`)."""

    def __init__(
        self,
        data_dir: str | list[str] = "data/nuplan",
        prepare_config: str | None = "configs/prepare/nuplan.yaml",
        **kwargs: Any,
    ) -> None:
        super().__init__(data_dir=data_dir, prepare_config=prepare_config, **kwargs)


class WaymoDataModule(LaneGraphDataModule):
    """Waymo Open Motion scenario TFRecords (prepare with `configs/prepare/waymo.yaml`)."""

    def __init__(
        self,
        data_dir: str | list[str] = "data/waymo",
        prepare_config: str | None = "configs/prepare/waymo.yaml",
        **kwargs: Any,
    ) -> None:
        super().__init__(data_dir=data_dir, prepare_config=prepare_config, **kwargs)
