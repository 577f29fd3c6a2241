"""Where an evaluation keeps its finished chains: ``OUT/chains.jsonl`` (one process) and
``OUT/parts/rank-I-of-N.jsonl`` (one file per rank), one JSON line per chain, appended and fsync'd
the moment the chain finishes. Every run reads all of them, so a chain finished by any process is
never run again.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from robobert.evaluate.rollout import ChainResult
from robobert.evaluate.sequences import EvalChain
from robobert.files import atomic_write_json
from robobert.ranks import Shard

RESULTS_FILE = "chains.jsonl"
PARTS_DIR = "parts"  # OUT/parts/rank-I-of-N.jsonl: the chains each rank finished
MERGED = "merged.json"  # OUT/parts/merged.json: the result files (name, size) the last report was written from


def load_finished(path: Path, repair: bool = True) -> dict[int, ChainResult]:
    """Finished chains stored in a ``chains.jsonl``; a torn last line (interrupted write) is dropped,
    and removed from the file when ``repair`` (only its writer may: another rank may be appending)."""
    if not path.is_file():
        return {}
    lines = path.read_text().splitlines()
    done: dict[int, ChainResult] = {}
    kept = []
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            result = ChainResult.from_dict(json.loads(line))
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
            if n == len(lines):  # the write of the last chain was cut: run it again
                break
            raise ValueError(f"{path}, line {n}: not a chain result ({e}); remove the line or the file") from e
        done[result.index] = result
        kept.append(line)
    if repair and len(kept) != sum(1 for line in lines if line.strip()):
        path.write_text("".join(k + "\n" for k in kept))
    return done


def append_result(path: Path, result: ChainResult) -> None:
    """Append one finished chain to ``path`` as a JSON line, durably (fsync'd)."""
    with path.open("a") as f:
        f.write(json.dumps(result.to_dict()) + "\n")
        f.flush()
        os.fsync(f.fileno())


def result_files(out: Path) -> list[Path]:
    """Every file of ``out`` holding finished chains: ``chains.jsonl`` and the ranks' parts."""
    files = [out / RESULTS_FILE] if (out / RESULTS_FILE).is_file() else []
    return files + sorted((out / PARTS_DIR).glob("rank-*-of-*.jsonl"))


def own_results_file(out: Path, shard: Shard) -> Path:
    """Where ``shard`` appends its chains: ``chains.jsonl`` for one process, else its part."""
    return out / PARTS_DIR / f"{shard.name}.jsonl" if shard.sharded else out / RESULTS_FILE


def load_all_finished(out: Path, selected: list[EvalChain], own: Path | None = None) -> dict[int, ChainResult]:
    """The selected chains finished in any result file of ``out`` (``own`` is repaired if torn), each
    checked against the chain list."""
    by_index = {c.index: c for c in selected}
    done: dict[int, ChainResult] = {}
    for path in result_files(out):
        for idx, res in load_finished(path, repair=path == own).items():
            if idx not in by_index:
                continue
            if tuple(res.tasks) != tuple(by_index[idx].tasks):
                raise ValueError(
                    f"{path}: chain {idx} was stored with tasks {res.tasks}, the fixed list now has "
                    f"{by_index[idx].tasks}; the stored results belong to another chain list"
                )
            done.setdefault(idx, res)
    return done


def missing_hint(out: Path, missing: list[tuple[int, int]]) -> str:
    """Which chains are missing (``(position, index)`` pairs) and which ranks of the parts' split own them."""
    first = ", ".join(str(i) for _, i in missing[:8]) + (", ..." if len(missing) > 8 else "")
    counts = {int(p.stem.rsplit("-", 1)[1]) for p in (out / PARTS_DIR).glob("rank-*-of-*.jsonl")}
    if len(counts) != 1:
        return f"chains {first}; run the missing ranks again with the same command"
    n = counts.pop()
    ranks = sorted({Shard(0, n).owner(pos) for pos, _ in missing})
    return f"chains {first}; re-run rank(s) {', '.join(map(str, ranks))} of {n} (--shard I/{n})"


def _signature(out: Path) -> list[list]:
    return [[p.name, p.stat().st_size] for p in result_files(out)]


def already_merged(out: Path) -> bool:
    """True when the report was written from the result files as they are now (two ranks finishing at
    the same moment: the second need not write it again)."""
    try:
        return json.loads((out / PARTS_DIR / MERGED).read_text()) == _signature(out)
    except (OSError, json.JSONDecodeError):
        return False


def mark_merged(out: Path) -> None:
    """Record the result files the report was just written from."""
    atomic_write_json(out / PARTS_DIR / MERGED, _signature(out), indent=None)
