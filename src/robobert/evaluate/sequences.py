"""Deterministic evaluation chains: 5 subtasks of 5 distinct categories whose preconditions hold.

CALVIN's generator, re-implemented from its description: the ``total`` chains (1000) are split as
evenly as possible over the valid initial states (the first ``total % n_states`` states get one
more); for initial state number ``i`` a legacy NumPy generator seeded with ``i`` draws 5 distinct
tasks at a time from the task list (in the model's task order) and keeps a draw when
:meth:`SymbolicModel.is_valid_chain` accepts it, until that state has its share; finally the
(state, chain) pairs are shuffled by a generator seeded with 0, so that any prefix of the list covers
many initial states. ``--chains N`` evaluates the first N chains of that fixed list, so two runs
(and two machines) always evaluate the same chains, each recorded with its index.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from robobert.files import atomic_write_json
from robobert.task_model import CALVIN, SymbolicModel

CHAIN_LENGTH = 5
NUM_CHAINS = 1000
_GENERATOR_VERSION = 1  # bump when the generation procedure changes: invalidates the disk cache


@dataclass(frozen=True)
class EvalChain:
    """One evaluation sequence: its index in the fixed list, its initial symbolic state, its tasks."""

    index: int
    initial_state: Mapping[str, Any]
    tasks: tuple[str, ...]

    def to_dict(self) -> dict[str, Any]:
        return {"index": self.index, "initial_state": dict(self.initial_state), "tasks": list(self.tasks)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "EvalChain":
        return cls(int(data["index"]), dict(data["initial_state"]), tuple(data["tasks"]))


def chains_per_state(total: int, n_states: int) -> list[int]:
    """How many chains each initial state gets: ``total`` split as evenly as possible, earlier states first."""
    base, extra = divmod(total, n_states)
    return [base + (1 if i < extra else 0) for i in range(n_states)]


def sample_chains_for_state(
    state: Mapping[str, Any], count: int, seed: int, model: SymbolicModel = CALVIN, length: int = CHAIN_LENGTH
) -> list[tuple[str, ...]]:
    """``count`` valid chains for one initial state, drawn by rejection with a generator seeded by ``seed``."""
    if length > len(set(model.categories.values())):
        raise ValueError(f"chains of {length} distinct categories are impossible: the model has fewer categories")
    # rng.permutation(n)[:length] is what RandomState.choice(pool, length, replace=False) draws
    rng = np.random.RandomState(seed)
    names = model.task_order
    cats = [model.categories[t] for t in names]
    out: list[tuple[str, ...]] = []
    attempts = 0
    while len(out) < count:
        idx = rng.permutation(len(names))[:length].tolist()
        attempts += 1
        if len({cats[i] for i in idx}) == length:  # cheap test first; is_valid_chain repeats it
            draw = tuple(names[i] for i in idx)
            if model.is_valid_chain(state, draw):
                out.append(draw)
        if attempts > 1_000_000 and not out:
            raise RuntimeError(f"no valid chain found for initial state {dict(state)} after {attempts} draws")
    return out


def _model_key(model: SymbolicModel, total: int, length: int) -> str:
    """A hash of everything the generated list depends on (names the disk-cache file)."""
    spec = {
        "version": _GENERATOR_VERSION,
        "total": total,
        "length": length,
        "order": list(model.task_order),
        "categories": {t: model.categories[t] for t in model.task_order},
        "alternatives": {t: repr(model.alternatives[t]) for t in model.task_order},
        "initial_states": [repr(sorted(s.items())) for s in model.initial_states],
    }
    return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:16]


def cache_dir() -> Path:
    """Where generated chain lists are cached: ``$ROBOBERT_CACHE_DIR`` or ``~/.cache/robobert``."""
    return Path(os.environ.get("ROBOBERT_CACHE_DIR") or Path.home() / ".cache" / "robobert")


def _compute(total: int, model: SymbolicModel, length: int) -> list[EvalChain]:
    states = list(model.initial_states)
    counts = chains_per_state(total, len(states))
    pairs: list[tuple[Mapping[str, Any], tuple[str, ...]]] = []
    for i, (state, count) in enumerate(zip(states, counts)):
        pairs.extend((state, chain) for chain in sample_chains_for_state(state, count, i, model, length))
    np.random.RandomState(0).shuffle(pairs)
    return [EvalChain(k, dict(state), chain) for k, (state, chain) in enumerate(pairs)]


@functools.lru_cache(maxsize=8)
def _generate(total: int, model: SymbolicModel, length: int, use_disk_cache: bool) -> tuple[EvalChain, ...]:
    path = cache_dir() / f"eval_chains_{_model_key(model, total, length)}.json"
    if use_disk_cache and path.is_file():
        try:
            chains = [EvalChain.from_dict(d) for d in json.loads(path.read_text())]
            if len(chains) == total and all(model.is_valid_chain(c.initial_state, c.tasks) for c in chains):
                return tuple(chains)
        except (ValueError, KeyError, TypeError):
            pass  # a damaged cache file is regenerated below
    if use_disk_cache:
        print(f"generating the {total} fixed evaluation chains (once; cached in {path.parent})", file=sys.stderr)
    chains = _compute(total, model, length)
    if use_disk_cache:
        try:
            atomic_write_json(path, [c.to_dict() for c in chains], indent=None)
        except OSError:
            pass  # a read-only home only costs the regeneration next time
    return tuple(chains)


def generate_chains(
    total: int = NUM_CHAINS, model: SymbolicModel = CALVIN, length: int = CHAIN_LENGTH, use_disk_cache: bool = True
) -> list[EvalChain]:
    """The fixed list of ``total`` evaluation chains (deterministic).

    Generating CALVIN's 1000 takes some 20 s of rejection sampling, so the list is cached in memory
    and on disk (:func:`cache_dir`); a cached list is checked against the model before use.
    """
    if total < 1:
        raise ValueError(f"total must be positive, got {total}")
    return list(_generate(total, model, length, use_disk_cache))


def first_chains(n: int, total: int = NUM_CHAINS, model: SymbolicModel = CALVIN) -> list[EvalChain]:
    """The first ``n`` chains of the fixed list of ``total`` (what ``robobert eval --chains n`` runs)."""
    if not 1 <= n <= total:
        raise ValueError(f"--chains must be between 1 and {total}, got {n}")
    return generate_chains(total, model)[:n]
