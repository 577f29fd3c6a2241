"""Language pools: which instruction a training sample carries (the paper's two stages).

- ``"standard"`` (stage 1): one sentence per task, its name with underscores replaced by spaces
  (``rotate_red_block_left`` -> ``"rotate red block left"``).
- ``"natural"`` (stage 2): the training annotations of the task found in the dataset itself.
- ``"natural+standard"``: both.

Sentences of an exclusion list (the evaluation sentences) are never in any pool.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import TYPE_CHECKING, get_args

from robobert.data.config import LanguageMode

if TYPE_CHECKING:
    import torch


def standard_sentence(task: str) -> str:
    """The paper's "standard language" of a task: its name with underscores replaced by spaces."""
    return task.replace("_", " ")


class LanguagePool:
    """Per-task sentence pools built from ``(task, sentence)`` training annotations.

    ``pool[task]`` is the tuple of sentences a sample of ``task`` may carry, sorted and without
    duplicates (deterministic). Raises ``ValueError`` for an unknown mode, or when exclusions leave
    a task of the data with no sentence.
    """

    def __init__(self, annotations: Iterable[tuple[str, str]], mode: LanguageMode = "standard",
                 exclude: Iterable[str] = ()) -> None:
        if mode not in get_args(LanguageMode):
            raise ValueError(f"unknown language mode '{mode}'; expected one of {list(get_args(LanguageMode))}")
        self.mode = mode
        self.exclude = frozenset(s.strip() for s in exclude)
        natural: dict[str, set[str]] = {}
        for task, sentence in annotations:
            natural.setdefault(task, set()).add(sentence.strip())
        pools: dict[str, tuple[str, ...]] = {}
        for task, sentences in natural.items():
            chosen = set()
            if mode in ("natural", "natural+standard"):
                chosen |= sentences
            if mode in ("standard", "natural+standard"):
                chosen.add(standard_sentence(task))
            chosen -= self.exclude
            if not chosen:
                raise ValueError(f"language pool '{mode}': every sentence of task '{task}' is excluded")
            pools[task] = tuple(sorted(chosen))
        self._pools = pools

    @property
    def tasks(self) -> tuple[str, ...]:
        return tuple(sorted(self._pools))

    def __getitem__(self, task: str) -> tuple[str, ...]:
        try:
            return self._pools[task]
        except KeyError:
            raise KeyError(f"task '{task}' has no language pool (known: {self.tasks})") from None

    def sentences(self) -> set[str]:
        """Every sentence of every pool."""
        return {s for p in self._pools.values() for s in p}

    def choose(self, task: str, u: float) -> str:
        """The sentence of ``task`` picked by ``u`` in [0, 1) (uniform over the pool)."""
        pool = self[task]
        return pool[min(int(u * len(pool)), len(pool) - 1)]

    def __repr__(self) -> str:
        return f"LanguagePool(mode={self.mode!r}, tasks={len(self._pools)}, sentences={len(self.sentences())})"


class InstructionContrastSampler:
    """The sentences of a stage's language pool, with task ids, for the instruction contrast
    (:mod:`robobert.policy.instruction_contrast`; ``TrainConfig.instruction_contrast``).

    ``sampler(step, micro, rank) -> (sentences, labels (N,) int64)``: every (task, sentence) pair of ``pool``
    when there are at most ``n``, else ``n`` of them drawn without replacement, the same for the same
    ``(seed, step, micro, rank)`` (so a resumed stage draws what it would have drawn). Task ids index
    ``pool.tasks``. Raises ValueError for ``n < 2`` or a pool of one task (nothing to contrast).
    """

    def __init__(self, pool: LanguagePool, n: int, seed: int = 0) -> None:
        if n < 2:
            raise ValueError(f"instruction contrast needs at least 2 sentences per step, got {n}")
        if len(pool.tasks) < 2:
            raise ValueError(f"instruction contrast needs at least two tasks in the language pool, got {pool.tasks}")
        self.pairs = [(i, s) for i, t in enumerate(pool.tasks) for s in pool[t]]
        self.n = min(n, len(self.pairs))
        self.seed = seed

    def __call__(self, step: int, micro: int = 0, rank: int = 0) -> tuple[list[str], "torch.Tensor"]:
        import numpy as np
        import torch

        if self.n == len(self.pairs):
            chosen = self.pairs
        else:
            rng = np.random.default_rng([self.seed, step, micro, rank])
            chosen = [self.pairs[k] for k in rng.choice(len(self.pairs), self.n, replace=False)]
        return [s for _, s in chosen], torch.tensor([i for i, _ in chosen], dtype=torch.int64)
