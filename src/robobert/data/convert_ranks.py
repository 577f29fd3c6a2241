"""Conversion over ranks: each rank writes its part of the store, the last one merges them.

The store's rows (the kept frames of the source's episodes, in order) are cut into ``N`` contiguous
runs of whole chunks, one per rank (:func:`part_chunks`: equal frame counts, whatever the episode
lengths). Rank ``I`` writes its rows into ``DST.parts/rank-I-of-N/`` with its own ``progress.json``,
so it resumes alone after a crash. The rank that finds every part complete (under the folder's
lock) concatenates the parts into ``DST.partial`` and finishes it exactly as a one-process
conversion does (:func:`robobert.data.convert.finish_store`): the store is byte-identical to one
converted by one process. ``robobert convert SRC DST --merge`` runs that merge by hand. Keep ``N``
(and every option) the same when re-running ranks: parts of another split are not reused.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
from numpy.lib.format import open_memmap

from robobert.data.convert import (PROGRESS, ConversionPlan, check_destination, convert, finish_store, holds_plan,
                                   make_plan, pwrite_rows, write_chunks)
from robobert.data.sources import DataError, Source
from robobert.data.store import Store
from robobert.ranks import Shard, folder_lock


def parts_dir(dst: Path) -> Path:
    """``DST.parts``: where the ranks write their parts."""
    return dst.parent / (dst.name + ".parts")


def part_chunks(n_chunks: int, shard: Shard) -> range:
    """The chunks of rank ``shard.index`` of ``shard.count``: a contiguous run, the runs differing by
    at most one chunk."""
    return range(shard.index * n_chunks // shard.count, (shard.index + 1) * n_chunks // shard.count)


def part_complete(plan: ConversionPlan, folder: Path, chunks: range) -> bool:
    """True when ``folder`` holds every chunk of ``chunks`` for this plan."""
    try:
        progress = json.loads((folder / PROGRESS).read_text())
    except (OSError, json.JSONDecodeError):
        return False
    return progress.get("plan_id") == plan.plan_id and set(chunks) <= set(progress.get("done", []))


def missing_ranks(plan: ConversionPlan, dst: Path, count: int) -> list[int]:
    """The ranks of ``count`` whose part is not complete yet."""
    return [i for i in range(count)
            if not part_complete(plan, parts_dir(dst) / Shard(i, count).name, part_chunks(plan.n_chunks, Shard(i, count)))]


def convert_shard(src: str | Path, dst: str | Path, shard: Shard, format: str = "auto", scenes: tuple[str, ...] = (),
                  chunk_frames: int = 256, workers: int = 4, overwrite: bool = False, progress: bool = True,
                  source: Source | None = None, on_chunk: Callable[[int], None] | None = None) -> Store | None:
    """:func:`robobert.data.convert.convert` (same arguments) as rank ``shard``: write its part, and
    merge when it completes the set. Returns the store when this rank merged (or found it done), else
    None. One rank (``Shard()``) is a plain conversion."""
    if not shard.sharded:
        return convert(src, dst, format, scenes, chunk_frames, workers, overwrite, progress, source, on_chunk)
    dst = Path(dst)
    plan = make_plan(src, format, tuple(scenes), chunk_frames, source)
    existing = check_destination(dst, plan, overwrite)
    if existing is not None:
        return existing
    return convert_part(plan, dst, shard, workers=workers, progress=progress, on_chunk=on_chunk)


def convert_part(plan: ConversionPlan, dst: Path, shard: Shard, workers: int = 4, progress: bool = True,
                 on_chunk: Callable[[int], None] | None = None) -> Store | None:
    """Write (or resume) rank ``shard``'s part; merge when it completes the set. Returns the store
    when this rank merged (or found it merged), else None."""
    parts = parts_dir(dst)
    write_chunks(plan, parts / shard.name, part_chunks(plan.n_chunks, shard), workers=workers, progress=progress,
                 on_chunk=on_chunk)
    with folder_lock(parts):
        if not holds_plan(dst, plan):
            if missing_ranks(plan, dst, shard.count):
                return None
            return merge_parts(plan, dst, shard.count)
    # another rank finishing at the same moment merged (and may have removed DST.parts before this
    # rank's lock re-created it: remove the lock file left behind)
    shutil.rmtree(parts, ignore_errors=True)
    return Store(dst)


def merge_parts(plan: ConversionPlan, dst: Path, count: int) -> Store:
    """Concatenate the ``count`` complete parts into ``DST.partial``, finish and install the store,
    remove the parts."""
    missing = missing_ranks(plan, dst, count)
    if missing:
        raise DataError(f"{parts_dir(dst)}: the parts of rank(s) {', '.join(map(str, missing))} of {count} are "
                        f"not complete; run them again (--shard I/{count}), then merge")
    tmp = dst.parent / (dst.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    for key, s in plan.spec.items():
        path = tmp / f"{key}.npy"
        created = open_memmap(path, mode="w+", dtype=np.dtype(s.dtype), shape=(plan.n_frames, *s.shape))
        offset, row_bytes = created.offset, created.itemsize * int(np.prod(s.shape))
        del created
        fd = os.open(path, os.O_RDWR)
        try:
            for i in range(count):
                chunks = part_chunks(plan.n_chunks, Shard(i, count))
                if not len(chunks):
                    continue
                row_lo = plan.chunk_rows(chunks.start)[0]
                part = np.load(parts_dir(dst) / Shard(i, count).name / f"{key}.npy", mmap_mode="r")
                for lo in range(0, len(part), plan.chunk_frames):  # one chunk in memory at a time
                    pwrite_rows(fd, offset + (row_lo + lo) * row_bytes, part[lo:lo + plan.chunk_frames])
                del part
        finally:
            os.close(fd)
    store = finish_store(plan, tmp, dst)
    shutil.rmtree(parts_dir(dst))
    return store


def merge(plan: ConversionPlan, dst: str | Path) -> Store:
    """``robobert convert SRC DST --merge``: the store from the parts in ``DST.parts`` (one split)."""
    dst = Path(dst)
    existing = check_destination(dst, plan, overwrite=False) if dst.exists() else None
    if existing is not None:
        return existing
    parts = parts_dir(dst)
    counts = {int(p.name.rsplit("-", 1)[1]) for p in parts.glob("rank-*-of-*") if p.is_dir()}
    if len(counts) != 1:
        raise DataError(f"{parts}: " + ("no rank parts to merge" if not counts else
                                        f"parts of several splits ({sorted(counts)} ranks); keep one"))
    with folder_lock(parts):
        return merge_parts(plan, dst, counts.pop())
