"""A resumable, process-sharded batch order: the trainer's "data position".

``EpochBatchSampler`` orders one epoch, ``SeededSamples`` makes each sample's own randomness a
function of (seed, epoch, index), ``BatchStream`` chains epochs into the endless stream of batches the
trainer reads, remembering where it stands.

Every epoch has its own permutation of the dataset's windows, drawn from ``seed`` and the epoch
number only, so a run resumed at ``(epoch, batch)`` sees exactly the batches that an
uninterrupted run would have seen from there. With ``world_size`` processes (DDP) each global
batch of ``batch_size * world_size`` indices is split into contiguous per-process slices.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from typing import Any

import torch
from torch.utils.data import DataLoader, Dataset


@dataclasses.dataclass
class DataPosition:
    """Where the data stream stands: the next batch to read is batch ``batch`` of ``epoch``."""

    epoch: int = 0
    batch: int = 0

    def to_dict(self) -> dict[str, int]:
        return {"epoch": self.epoch, "batch": self.batch}

    @classmethod
    def from_dict(cls, d: dict) -> "DataPosition":
        return cls(epoch=int(d["epoch"]), batch=int(d["batch"]))


def epoch_seed(seed: int, epoch: int) -> int:
    """The seed of ``epoch``'s permutation (and of its DataLoader workers)."""
    return (int(seed) * 1_000_003 + int(epoch) * 7_919 + 17) % (2**63 - 1)


class EpochBatchSampler:
    """Yields lists of dataset indices (one per-process batch) for one epoch, starting at a batch.

    ``len(self)`` is the number of full global batches per epoch (the last partial one is dropped,
    so every process always gets a batch of exactly ``batch_size``).
    """

    def __init__(self, num_samples: int, batch_size: int, *, seed: int, epoch: int, start_batch: int = 0,
                 rank: int = 0, world_size: int = 1):
        if batch_size <= 0 or world_size <= 0 or not 0 <= rank < world_size:
            raise ValueError(f"bad sampler geometry: batch_size={batch_size}, rank={rank}, world_size={world_size}")
        global_batch = batch_size * world_size
        if num_samples < global_batch:
            raise ValueError(
                f"the training set has {num_samples} windows, fewer than one global batch of "
                f"{global_batch} ({batch_size} per process x {world_size} processes): lower --batch-size "
                f"or record more data")
        self.num_samples = num_samples
        self.batch_size = batch_size
        self.seed = seed
        self.epoch = epoch
        self.start_batch = start_batch
        self.rank = rank
        self.world_size = world_size
        self.batches_per_epoch = num_samples // global_batch
        if not 0 <= start_batch <= self.batches_per_epoch:
            raise ValueError(f"start batch {start_batch} outside the epoch's {self.batches_per_epoch} batches")

    def __len__(self) -> int:
        return self.batches_per_epoch - self.start_batch

    def __iter__(self) -> Iterator[list[int]]:
        g = torch.Generator().manual_seed(epoch_seed(self.seed, self.epoch))
        perm = torch.randperm(self.num_samples, generator=g).tolist()
        global_batch = self.batch_size * self.world_size
        for b in range(self.start_batch, self.batches_per_epoch):
            start = b * global_batch + self.rank * self.batch_size
            yield perm[start:start + self.batch_size]


class SeededSamples(Dataset):
    """Each sample's own randomness (e.g. the instruction drawn from the language pool) comes from a
    seed fixed by (run seed, epoch, index), whatever process or DataLoader worker reads it and
    whatever the global RNG state is: resuming mid-epoch or changing ``num_workers`` reads the same
    samples."""

    def __init__(self, dataset: Dataset, seed: int, epoch: int):
        self.dataset, self.base = dataset, epoch_seed(seed, epoch)

    def __len__(self) -> int:
        return len(self.dataset)  # type: ignore[arg-type]

    def __getitem__(self, i: int) -> Any:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed((self.base * 1_000_033 + int(i)) % (2**63 - 1))
            return self.dataset[i]


class BatchStream:
    """Endless per-process batches across epochs; ``position`` is the next batch to be read."""

    def __init__(self, dataset: Dataset, *, batch_size: int, seed: int, num_workers: int, start: DataPosition,
                 rank: int, world_size: int, pin_memory: bool):
        self.dataset, self.batch_size, self.seed = dataset, batch_size, seed
        self.num_workers, self.rank, self.world_size, self.pin_memory = num_workers, rank, world_size, pin_memory
        self.position = DataPosition(start.epoch, start.batch)
        self._it: Iterator | None = None

    def _open(self) -> None:
        sampler = EpochBatchSampler(len(self.dataset), self.batch_size, seed=self.seed,  # type: ignore[arg-type]
                                    epoch=self.position.epoch, start_batch=self.position.batch,
                                    rank=self.rank, world_size=self.world_size)
        if len(sampler) == 0:
            self.position = DataPosition(self.position.epoch + 1, 0)
            return self._open()
        loader = DataLoader(SeededSamples(self.dataset, self.seed, self.position.epoch), batch_sampler=sampler,
                            num_workers=self.num_workers, pin_memory=self.pin_memory,
                            generator=torch.Generator().manual_seed(epoch_seed(self.seed, self.position.epoch)),
                            persistent_workers=False)
        self._it = iter(loader)
        self.batches_per_epoch = sampler.batches_per_epoch

    def __next__(self) -> dict[str, Any]:
        if self._it is None:
            self._open()
        try:
            batch = next(self._it)  # type: ignore[arg-type]
        except StopIteration:
            self.position = DataPosition(self.position.epoch + 1, 0)
            self._open()
            batch = next(self._it)  # type: ignore[arg-type]
        self.position = DataPosition(self.position.epoch, self.position.batch + 1)
        if self.position.batch >= self.batches_per_epoch:
            self.position = DataPosition(self.position.epoch + 1, 0)
            self._it = None
        return batch

    def close(self) -> None:
        self._it = None
