"""``robobert convert``: any registered source -> the fast store, once, resumable and validated.

The store is written into ``DST.partial`` chunk by chunk (``progress.json`` lists the finished
chunks), validated (frame counts, shapes, finite actions, SHA-256 of every array), given its
manifest and only then renamed to ``DST``. An interrupted conversion resumes from its last
finished chunk; an error leaves any existing ``DST`` untouched. ``DST.partial`` carries a
``.robobert`` marker: a folder of that name the tool did not write is never deleted.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import sys
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from numpy.lib.format import open_memmap

from robobert.data.formats import open_source
from robobert.data.sources import Annotation, DataError, FrameSpec, Source, match_scenes
from robobert.data.stats import action_stats, stats_to_json
from robobert.files import MARKER, atomic_write_json, install_folder, is_owned, mark_owned
from robobert.data.store import MANIFEST, STORE_FORMAT, STORE_VERSION, Store, file_sha256, is_store

PROGRESS = "progress.json"
PARTIAL_KIND = "convert-partial"


def _scene_of(frame: int, scenes: dict[str, tuple[int, int]] | None) -> str | None:
    if not scenes:
        return None
    for name, (a, b) in scenes.items():
        if a <= frame <= b:
            return name
    return None


def plan_conversion(source: Source, scenes: tuple[str, ...] = ()) -> tuple[np.ndarray, list[dict]]:
    """Which source frames go into the store, and the annotation records of the manifest.

    Returns ``frame_ids`` (sorted, unique: the union of the kept annotation windows) and one record
    per kept annotation with its row range in the store, episode index and scene.
    """
    where = str(source.path)
    episodes = source.episodes()
    all_scenes = source.scenes()
    selected = match_scenes(all_scenes, scenes, where) if scenes else all_scenes
    kept: list[tuple[Annotation, int, str | None]] = []
    starts = np.array([e[0] for e in episodes])
    for i, a in enumerate(source.annotations()):
        k = int(np.searchsorted(starts, a.start, side="right")) - 1
        if k < 0 or a.end > episodes[k][1]:
            raise DataError(f"{where}: annotation {i} ({a.start}..{a.end}, '{a.task}') is not inside one "
                            "episode of ep_start_end_ids")
        scene = _scene_of(a.start, all_scenes)
        if scenes and (scene not in selected or _scene_of(a.end, all_scenes) != scene):
            continue
        kept.append((a, k, scene))
    if not kept:
        raise DataError(f"{where}: no annotation windows to convert" + (f" in scenes {list(scenes)}" if scenes else ""))
    frame_ids = np.unique(np.concatenate([np.arange(a.start, a.end + 1) for a, _, _ in kept]))
    records = []
    for a, k, scene in kept:
        row = int(np.searchsorted(frame_ids, a.start))
        records.append({"start": row, "length": a.end - a.start + 1, "task": a.task, "sentence": a.sentence,
                        "episode": k, "scene": scene, "frame_start": a.start})
    return frame_ids.astype(np.int64), records


def _describe_store(path: Path) -> str:
    try:
        m = json.loads((path / MANIFEST).read_text())
        return f"{m['n_frames']} frames from {m['source']['path']}"
    except (OSError, ValueError, KeyError, TypeError):
        return "unreadable manifest"


def is_own_partial(folder: Path) -> bool:
    """Whether ``folder`` is an unfinished conversion (or part) of this tool: its marker, or (folders of
    earlier versions) a progress.json / manifest.json carrying a plan id."""
    if is_owned(folder, PARTIAL_KIND):
        return True
    for name in (PROGRESS, MANIFEST):
        try:
            if "plan_id" in json.loads((folder / name).read_text()):
                return True
        except (OSError, ValueError, TypeError):
            continue
    return False


def prepare_partial(folder: Path, resumable: bool, progress: bool = True) -> None:
    """Make ``folder`` an empty (or, when ``resumable``, the kept) unfinished conversion carrying the
    marker; a folder of that name this tool did not write is refused, never deleted."""
    if folder.exists():
        if not is_own_partial(folder):
            raise DataError(f"{folder} exists and was not written by robobert convert; it is left alone: move it "
                            f"away or convert to another destination")
        if not resumable:
            if progress:
                print(f"note: {folder} holds an unfinished conversion of another source or with other options; "
                      "starting over", file=sys.stderr)
            shutil.rmtree(folder)
    folder.mkdir(parents=True, exist_ok=True)
    mark_owned(folder, PARTIAL_KIND)


def _resumable_chunks(tmp: Path, plan_id: str, n_chunks: int, keys: list[str]) -> set[int]:
    """Chunks already durable in ``tmp`` for this plan (empty: start over)."""
    if not all((tmp / f"{k}.npy").is_file() for k in keys):
        return set()
    for name in (PROGRESS, MANIFEST):
        try:
            data = json.loads((tmp / name).read_text())
        except (OSError, json.JSONDecodeError):
            continue
        if data.get("plan_id") != plan_id:
            continue
        if name == MANIFEST and data.get("complete"):
            return set(range(n_chunks))
        if name == PROGRESS and isinstance(data.get("done"), list):
            return {int(c) for c in data["done"] if 0 <= int(c) < n_chunks}
    return set()


@dataclasses.dataclass
class ConversionPlan:
    """What a conversion writes: the source, its per-frame arrays, the kept frames, their chunking.

    ``plan_id`` hashes everything the store's bytes depend on (the source's fingerprint, scenes,
    chunk size, kept frames, array shapes): a resume, a rank's part and a merge must all share it.
    """

    source: Source
    src: Path
    spec: dict[str, FrameSpec]
    frame_ids: np.ndarray
    records: list[dict]
    scenes: tuple[str, ...]
    chunk_frames: int
    plan: dict
    plan_id: str

    @property
    def n_frames(self) -> int:
        return len(self.frame_ids)

    @property
    def n_chunks(self) -> int:
        return (self.n_frames + self.chunk_frames - 1) // self.chunk_frames

    def chunk_rows(self, c: int) -> tuple[int, int]:
        """Store rows ``lo .. hi-1`` of chunk ``c``."""
        return c * self.chunk_frames, min(self.n_frames, (c + 1) * self.chunk_frames)


def make_plan(src: str | Path, format: str = "auto", scenes: tuple[str, ...] = (), chunk_frames: int = 256,
              source: Source | None = None) -> ConversionPlan:
    """Open the source (unless given) and plan its conversion; raises :class:`DataError`."""
    if isinstance(chunk_frames, bool) or not isinstance(chunk_frames, int) or chunk_frames < 1:
        raise DataError(f"chunk_frames (--chunk-frames) must be a positive number of frames, got {chunk_frames!r}")
    source = source or open_source(src, format)
    spec = source.frame_spec()
    missing = [c for c in source.cameras if c not in spec] + [k for k in ("actions",) if k not in spec]
    if missing:
        raise DataError(f"{source.path}: frames lack {missing}")
    frame_ids, records = plan_conversion(source, tuple(scenes))
    plan = {"fingerprint": source.fingerprint(), "scenes": list(scenes), "chunk_frames": chunk_frames,
            "frames_sha256": hashlib.sha256(frame_ids.tobytes()).hexdigest(),
            "spec": {k: [list(s.shape), s.dtype] for k, s in spec.items()}}
    plan_id = hashlib.sha256(json.dumps(plan, sort_keys=True).encode()).hexdigest()
    return ConversionPlan(source, Path(src), spec, frame_ids, records, tuple(scenes), chunk_frames, plan, plan_id)


def holds_plan(dst: Path, plan: ConversionPlan) -> bool:
    """True when ``dst`` is a finished store of this plan."""
    return is_store(dst) and json.loads((dst / MANIFEST).read_text()).get("plan_id") == plan.plan_id


def check_destination(dst: Path, plan: ConversionPlan, overwrite: bool, quiet: bool = False) -> Store | None:
    """The finished store at ``dst`` when it holds this plan (nothing to do), else None; raises when
    ``dst`` is something else and may not be replaced. With ``overwrite`` it says which store goes."""
    if dst.exists() and not (is_store(dst) or (dst.is_dir() and not any(dst.iterdir()))):
        raise DataError(f"{dst} exists and is not a store; refusing to replace it")
    if dst.exists():
        if holds_plan(dst, plan) and not overwrite:
            return Store(dst)  # already converted from the same source with the same options
        if not overwrite:
            raise DataError(f"{dst} already exists (converted from another source or with other options); "
                            "pass overwrite=True (--overwrite) to replace it")
        if not quiet and is_store(dst):
            print(f"note: --overwrite: the store {dst} ({_describe_store(dst)}) is replaced once the new one is "
                  "complete", file=sys.stderr)
    return None


def convert(src: str | Path, dst: str | Path, format: str = "auto", scenes: tuple[str, ...] = (),
            chunk_frames: int = 256, workers: int = 4, overwrite: bool = False, progress: bool = True,
            source: Source | None = None, on_chunk: Callable[[int], None] | None = None) -> Store:
    """Convert the dataset at ``src`` into a store at ``dst`` and return it (opened).

    ``scenes`` keeps only annotations of those scenes (``("A", "B", "C")``). ``workers`` threads
    decode frames in parallel (sources overriding ``iter_frames`` are read sequentially).
    Re-running after an interruption resumes; re-running after completion returns the existing store
    (same source and options); a different store at ``dst`` is replaced only with ``overwrite``
    (after the new one is complete). ``source`` overrides opening ``src``;
    ``on_chunk(i)`` is called after chunk ``i`` is durable. Over ranks:
    :func:`robobert.data.convert_ranks.convert_shard`.
    """
    dst = Path(dst)
    plan = make_plan(src, format, tuple(scenes), chunk_frames, source)
    existing = check_destination(dst, plan, overwrite, quiet=not progress)
    if existing is not None:
        return existing
    tmp = dst.parent / (dst.name + ".partial")
    write_chunks(plan, tmp, range(plan.n_chunks), workers=workers, progress=progress, on_chunk=on_chunk)
    return finish_store(plan, tmp, dst)


def write_chunks(plan: ConversionPlan, folder: Path, chunks: range, workers: int = 4, progress: bool = True,
                 on_chunk: Callable[[int], None] | None = None) -> None:
    """Write the rows of the consecutive ``chunks`` into ``folder``'s arrays (one ``.npy`` per key, the
    rows of those chunks only), resuming from ``folder/progress.json``."""
    spec, frame_ids, chunk_frames = plan.spec, plan.frame_ids, plan.chunk_frames
    row_lo = plan.chunk_rows(chunks.start)[0] if len(chunks) else 0
    n = plan.chunk_rows(chunks.stop - 1)[1] - row_lo if len(chunks) else 0
    done: set[int] = set()
    if folder.exists() and is_own_partial(folder):
        done = _resumable_chunks(folder, plan.plan_id, plan.n_chunks, list(spec)) & set(chunks)
    prepare_partial(folder, resumable=bool(done), progress=progress)
    if n == 0:  # a rank with no chunks (more ranks than chunks) has an empty part
        atomic_write_json(folder / PROGRESS, {"plan_id": plan.plan_id, "plan": plan.plan, "done": []})
        return
    files = {}  # key -> (fd, data offset, bytes per row); rows are written with pwrite, not mmap
    for key, s in spec.items():
        path = folder / f"{key}.npy"
        if not (done and path.is_file()):
            created = open_memmap(path, mode="w+", dtype=np.dtype(s.dtype), shape=(n, *s.shape))
            del created  # header written, file sized (sparse); rows follow
        header = np.load(path, mmap_mode="r")
        if header.shape != (n, *s.shape):
            raise DataError(f"{path}: unexpected shape {header.shape} while resuming; delete {folder}")
        files[key] = (os.open(path, os.O_RDWR), header.offset, header.itemsize * int(np.prod(s.shape)))
        del header
    atomic_write_json(folder / PROGRESS, {"plan_id": plan.plan_id, "plan": plan.plan, "done": sorted(done)})

    from tqdm.auto import tqdm

    bar = tqdm(total=n, initial=sum(hi - lo for lo, hi in map(plan.chunk_rows, done)),
               desc=f"convert {plan.src.name}", unit="frame", disable=not progress)
    # sources that decode sequentially (videos) override iter_frames; others are read by threads
    source = plan.source
    sequential = type(source).iter_frames is not Source.iter_frames
    pool = ThreadPoolExecutor(max_workers=max(1, workers))
    try:
        for c in chunks:
            if c in done:
                continue
            lo, hi = plan.chunk_rows(c)
            buf = {k: np.empty((hi - lo, *s.shape), np.dtype(s.dtype)) for k, s in spec.items()}
            ids = frame_ids[lo:hi].tolist()
            if sequential:
                frames = (f for _, f in source.iter_frames(ids))
            else:
                frames = pool.map(source.read_frame, ids)
            for j, frame in enumerate(frames):
                for key, b in buf.items():
                    b[j] = frame[key]
            for key, (fd, offset, row_bytes) in files.items():
                pwrite_rows(fd, offset + (lo - row_lo) * row_bytes, buf[key])
            done.add(c)
            atomic_write_json(folder / PROGRESS, {"plan_id": plan.plan_id, "plan": plan.plan, "done": sorted(done)})
            bar.update(hi - lo)
            if on_chunk is not None:
                on_chunk(c)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        bar.close()
        for fd, _, _ in files.values():
            os.close(fd)


def pwrite_rows(fd: int, offset: int, rows: np.ndarray) -> None:
    """Write ``rows`` at byte ``offset`` of the open file ``fd`` and make them durable."""
    data = memoryview(np.ascontiguousarray(rows)).cast("B")
    written = 0
    while written < len(data):
        written += os.pwrite(fd, data[written:], offset + written)
    os.fdatasync(fd)


def finish_store(plan: ConversionPlan, tmp: Path, dst: Path) -> Store:
    """Statistics, frame ids, checksums and the manifest of the fully written ``tmp``; validate it and
    install it as ``dst``."""
    source, spec, frame_ids, n = plan.source, plan.spec, plan.frame_ids, plan.n_frames
    try:
        stats = action_stats(np.load(tmp / "actions.npy", mmap_mode="r"))
    except ValueError as e:
        raise DataError(f"{source.path}: {e}") from e
    np.save(tmp / "frame_ids.npy", frame_ids)
    manifest_arrays = {}
    for key in [*spec, "frame_ids"]:
        path = tmp / f"{key}.npy"
        arr = np.load(path, mmap_mode="r")
        expected = (n, *spec[key].shape) if key in spec else (n,)
        if arr.shape != expected:
            raise DataError(f"{path}: shape {arr.shape}, expected {expected}")
        manifest_arrays[key] = {"shape": list(arr.shape), "dtype": arr.dtype.str, "sha256": file_sha256(path)}
    manifest = {
        "format": STORE_FORMAT, "version": STORE_VERSION, "complete": True, "plan_id": plan.plan_id,
        "source": {"format": source.format_name, "path": plan.src.name, "scenes": list(plan.scenes)},
        "cameras": list(source.cameras), "n_frames": n, "arrays": manifest_arrays,
        "objects": list(source.label_objects() or ()),
        "action_stats": stats_to_json(stats), "episodes": [list(e) for e in source.episodes()],
        "scenes": {k: list(v) for k, v in (source.scenes() or {}).items()},
        "annotations": plan.records,
    }
    atomic_write_json(tmp / MANIFEST, manifest)
    (tmp / PROGRESS).unlink(missing_ok=True)  # a complete manifest of the same plan also lets a re-run finish
    store = Store(tmp)  # checks every array against the manifest just written
    _install(tmp, dst)
    store.path = dst
    return store


def _install(tmp: Path, dst: Path) -> None:
    """Make the finished ``tmp`` the store ``dst`` (:func:`robobert.files.install_folder`: fsync'd, by two
    renames); an existing ``dst`` is replaced only when it is a store or an empty folder."""
    (tmp / MARKER).unlink(missing_ok=True)  # the finished store carries no partial marker
    if dst.exists() and not (is_store(dst) or (dst.is_dir() and not any(dst.iterdir()))):
        raise DataError(f"{dst} exists and is not a store; refusing to replace it")
    install_folder(tmp, dst)
