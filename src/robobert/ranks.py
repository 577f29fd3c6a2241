"""Ranks: one share of a job split over processes and hosts, and the file lock its parts meet at.

A job (an evaluation's chains, a conversion's frames) is cut into ``count`` shares; the process
running share ``index`` is *rank* ``index`` of ``count``. The launchers users already have say which
rank a process is:

- ``torchrun`` and ``accelerate launch`` set ``RANK``, ``WORLD_SIZE`` and ``LOCAL_RANK``;
- a SLURM array passes ``--shard $SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT`` (array ``0-(N-1)``).

Ranks never talk to each other: each writes its part into the shared output folder, and the rank
that completes the set (checked under :func:`folder_lock`) merges the parts. A rank that died is
started again alone with the same shard.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import os
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import TypeVar

T = TypeVar("T")


@dataclasses.dataclass(frozen=True)
class Shard:
    """Rank ``index`` of ``count``; ``local_rank`` numbers the ranks of one host (picks its GPU)."""

    index: int = 0
    count: int = 1
    local_rank: int = 0

    def __post_init__(self) -> None:
        if self.count < 1 or not 0 <= self.index < self.count:
            raise ValueError(f"shard {self.index}/{self.count}: need 0 <= I < N (ranks count from 0)")
        if self.local_rank < 0:
            raise ValueError(f"local rank must be >= 0, got {self.local_rank}")

    @property
    def sharded(self) -> bool:
        """True when the job is split (more than one rank)."""
        return self.count > 1

    @property
    def name(self) -> str:
        """``rank-I-of-N``: names the rank's part in the shared folder."""
        return f"rank-{self.index}-of-{self.count}"

    def take(self, items: Sequence[T]) -> list[T]:
        """This rank's share of ``items``: every ``count``-th item from position ``index`` (a share of
        CALVIN's shuffled chain list mixes initial states and lengths like the whole list)."""
        return list(items[self.index::self.count])

    def owner(self, position: int) -> int:
        """The rank that :meth:`take` gives the item at ``position``."""
        return position % self.count

    @classmethod
    def parse(cls, text: str, env: Mapping[str, str] | None = None) -> "Shard":
        """``"I/N"`` (``--shard``); the local rank comes from ``LOCAL_RANK`` when set, else 0."""
        env = os.environ if env is None else env
        try:
            i, n = (int(p) for p in text.split("/"))
        except ValueError:
            raise ValueError(f"--shard takes I/N (rank I of N, counting from 0), got {text!r}") from None
        return cls(i, n, _int_env(env, "LOCAL_RANK", 0))

    @classmethod
    def from_env(cls, env: Mapping[str, str] | None = None) -> "Shard":
        """The rank ``torchrun`` / ``accelerate launch`` gave this process (one rank when none did)."""
        env = os.environ if env is None else env
        count = _int_env(env, "WORLD_SIZE", 1)
        index = _int_env(env, "RANK", 0)
        return cls(index, count, _int_env(env, "LOCAL_RANK", index if count > 1 else 0))

    @classmethod
    def resolve(cls, text: str | None, env: Mapping[str, str] | None = None) -> "Shard":
        """``--shard I/N`` when given, else the launcher's environment."""
        return cls.parse(text, env) if text else cls.from_env(env)


def _int_env(env: Mapping[str, str], key: str, default: int) -> int:
    value = env.get(key, "")
    if value == "":
        return default
    try:
        return int(value)
    except ValueError:
        raise ValueError(f"environment variable {key}={value!r} is not an integer") from None


def rank_device(device: str, shard: Shard) -> str:
    """The device of this rank: a bare ``"cuda"`` becomes ``cuda:LOCAL_RANK`` (modulo the host's GPU
    count, so that more ranks than GPUs share them); any explicit device stays as given."""
    if device != "cuda" or not shard.sharded:
        return device
    import torch

    count = torch.cuda.device_count() if torch.cuda.is_available() else 0
    return f"cuda:{shard.local_rank % count}" if count else device


@contextlib.contextmanager
def folder_lock(folder: str | Path, name: str = ".lock") -> Iterator[None]:
    """An exclusive ``flock`` on ``folder/name`` for the block: the ranks' meeting point (local disks
    and NFS v4 / Lustre mounted with locking honour it)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    fd = os.open(folder / name, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)
