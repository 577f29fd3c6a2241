"""Language pools: which instruction a training sample carries (the paper's two stages).

- ``"standard"`` (stage 1): one sentence per task, its name with underscores replaced by spaces
  (``rotate_red_block_left`` -> ``"rotate red block left"``).
- ``"natural"`` (stage 2): the training annotations of the task found in the dataset itself.
- ``"natural+standard"``: both.

Sentences of an exclusion list (the evaluation sentences) are never in any pool.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import get_args

from robobert.data.config import LanguageMode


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
