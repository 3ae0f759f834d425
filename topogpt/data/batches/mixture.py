"""A weighted mixture of training sets whose epochs have a length (litdata's `CombinedStreamingDataset` has none).

litdata draws every sample of a weighted mixture from a member chosen at random by weight and ends the epoch when
the first member runs dry: the epoch has no length Lightning can read, so fractional `val_check_interval`s and
`trainer.estimated_stepping_batches` (the end of the LR schedule) are undefined. `MixtureDataset` keeps litdata's
draws, state and resume, and gives the epoch the length of one pass over all members (the sum of their lengths on
this rank, in whole batches): a member drawn more often than its share of that length starts its next pass (its
scenes again, in the same shuffled order) instead of ending the epoch. Members therefore appear in the ratio of the
weights, whatever their sizes; with the default weights (by size) an epoch shows each scene about once.
"""

from __future__ import annotations

from typing import Any

from litdata import CombinedStreamingDataset
from litdata.streaming.combined import _CombinedDatasetIterator
from litdata.utilities.env import _WorkerEnv


class MixtureDataset(CombinedStreamingDataset):
    """Weighted mixture of litdata `StreamingDataset`s with epochs of `len(self)` samples (whole batches) per rank.

    Args:
        datasets: the members.
        seed: seed of the member draws.
        weights: sampling weight of each member (None: by size).
    """

    def __init__(self, datasets: list[Any], seed: int = 0, weights: list[float] | None = None) -> None:
        super().__init__(datasets, seed=seed, weights=weights, iterate_over_all=False)

    def get_len(self, num_workers: int, batch_size: int) -> int:
        """Samples of one epoch on this rank: the members' lengths summed, cut to whole batches."""
        self.num_workers, self.batch_size = num_workers, batch_size
        total = sum(self._get_len(d) for d in self._datasets)
        return total // batch_size * batch_size

    def __len__(self) -> int:
        return self.get_len(self.num_workers, self.batch_size)

    def _worker_quota(self, worker: int, workers: int) -> int:
        """Samples this loader worker yields in an epoch: whole batches, dealt round-robin as the DataLoader reads."""
        bs = int(self.batch_size)
        batches = self.get_len(self.num_workers, bs) // bs
        return (batches // workers + (worker < batches % workers)) * bs

    def __iter__(self) -> _CyclingIterator:
        env = _WorkerEnv.detect()
        yielded = None
        if self._num_samples_yielded is not None and env.rank in self._num_samples_yielded:
            yielded = self._num_samples_yielded.get(env.rank, 0)
        self._iterator = _CyclingIterator(
            self._datasets,
            self._seed,
            self._weights,
            self._use_streaming_dataloader,
            yielded,
            self.batch_size,
            self._batching_method,
            quota=self._worker_quota(env.rank, env.world_size),
        )
        return self._iterator


class _CyclingIterator(_CombinedDatasetIterator):
    """litdata's weighted draws, for `quota` samples; a member that runs dry starts its next pass."""

    def __init__(self, *args: Any, quota: int, **kwargs: Any) -> None:
        super().__init__(*args, iterate_over_all=False, **kwargs)
        self._left = quota - sum(self._num_samples_yielded)  # a resumed epoch has drawn some already

    def __next__(self) -> Any:
        if self._left <= 0:
            raise StopIteration
        self._left -= 1
        return super().__next__()

    def _get_sample(self, dataset_index: int) -> Any:
        try:
            return super()._get_sample(dataset_index)
        except StopIteration:
            self._dataset_iters[dataset_index] = iter(self._datasets[dataset_index])
            return super()._get_sample(dataset_index)  # an empty member still ends the epoch
