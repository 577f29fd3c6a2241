"""A resumable, process-sharded batch order: the trainer's "data position".

Every epoch has its own permutation of the dataset's windows, drawn from ``seed`` and the epoch
number only, so a run resumed at ``(epoch, batch)`` sees exactly the batches that an
uninterrupted run would have seen from there. With ``world_size`` processes (DDP) each global
batch of ``batch_size * world_size`` indices is split into contiguous per-process slices.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator

import torch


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
