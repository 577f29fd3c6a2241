"""Files and folders the tool writes: atomic writes, ownership markers, and the lock of a folder.

One home for the mechanics every area needs:

- **Atomic writes** (:func:`atomic_write_bytes` / ``_text`` / ``_json``): the data goes to a temporary
  file in the same folder, is ``fsync``\\ ed, and replaces the target in one ``os.replace``; the folder
  entry is ``fsync``\\ ed too. A process killed at any moment leaves the old file or the new one, never a
  torn one.
- **Folder swaps** (:func:`staging_folder`, :func:`install_folder`, :func:`writing_folder`): a folder is
  written in full beside its destination (``.tmp-<name>``), every file in it is ``fsync``\\ ed, then it
  either replaces the destination whole or has its files moved in one at a time
  (:func:`move_files_into`), keeping whatever else the destination holds (a user's results beside a policy).
- **Ownership markers** (:func:`mark_owned`, :func:`is_owned`): a folder the tool creates for its own
  bookkeeping (an unfinished conversion, a replaced store) carries a small ``.robobert`` file naming
  what wrote it, so that the tool deletes only folders it recognises as its own.
- **Folder locks** (:class:`FolderLock`): an advisory ``flock`` on ``<folder>/.robobert.lock``, held
  while a job writes into the folder. The kernel releases it when the process dies, so a lock left by a
  killed process is recognised as stale and simply taken over.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import sys
from pathlib import Path
from typing import Any, Iterator

MARKER = ".robobert"
LOCK_FILE = ".robobert.lock"
STAGING_PREFIX = ".tmp-"    # a folder being written: ``<parent>/.tmp-<name>`` until it is installed as ``<name>``
_ASIDE_PREFIX = ".old-"     # holds a replaced folder between the two renames of install_folder(keep_others=False)
RUN_CONFIG = "run_config.json"  # a training run's configuration, in its folder (a quickstart's: in train/)


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # some platforms cannot open folders; the rename is still atomic
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Replace ``path`` by ``data`` atomically and durably (parent folders are created)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    _fsync_dir(path.parent)
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    """:func:`atomic_write_bytes` of UTF-8 text."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | Path, data: Any, indent: int | None = 2) -> Path:
    """:func:`atomic_write_bytes` of ``json.dumps(data)`` (with a final newline)."""
    return atomic_write_text(path, json.dumps(data, indent=indent) + "\n")


def move_files_into(src: str | Path, dst: str | Path) -> list[str]:
    """Move every file of the folder ``src`` (recursively) into ``dst`` and remove ``src``.

    Each file replaces its namesake in ``dst`` atomically (``os.replace``, same file system);
    entries of ``dst`` that ``src`` lacks are kept. Returns the relative paths installed. Killed midway,
    ``dst`` holds for each file the old or the new version; running it again completes the move.
    """
    src, dst = Path(src), Path(dst)
    dst.mkdir(parents=True, exist_ok=True)
    moved = []
    for path in sorted(p for p in src.rglob("*") if p.is_file() or p.is_symlink()):
        rel = path.relative_to(src)
        target = dst / rel
        if target.is_dir() and not target.is_symlink():
            raise FileExistsError(f"{target} is a folder; cannot replace it with the file {path}")
        target.parent.mkdir(parents=True, exist_ok=True)
        os.replace(path, target)
        moved.append(str(rel))
    for folder in {dst / Path(r).parent for r in moved}:
        _fsync_dir(folder)
    shutil.rmtree(src, ignore_errors=True)
    return moved


def _fsync_tree(folder: Path) -> None:
    """``fsync`` every file under ``folder`` and every folder entry, so a rename of it publishes complete data."""
    for path in folder.rglob("*"):
        if path.is_file() and not path.is_symlink():
            with open(path, "rb") as f:
                os.fsync(f.fileno())
    for sub in [folder, *(p for p in folder.rglob("*") if p.is_dir() and not p.is_symlink())]:
        _fsync_dir(sub)


def staging_folder(dest: str | Path) -> Path:
    """The empty folder ``<parent>/.tmp-<name>`` in which ``dest`` is written before :func:`install_folder`
    makes it ``dest`` (a left-over of an earlier write that was killed is removed first)."""
    dest = Path(dest)
    tmp = dest.with_name(f"{STAGING_PREFIX}{dest.name}")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    return tmp


def install_folder(staged: str | Path, dest: str | Path, *, keep_others: bool = False) -> Path:
    """Make the finished folder ``staged`` (same file system) the folder ``dest``, durably.

    Every file of ``staged`` is ``fsync``\\ ed first. ``keep_others=False``: ``staged`` replaces ``dest``
    whole, by two renames (the old ``dest`` goes aside, then is removed), so ``dest`` is never a mix of old and
    new files. ``keep_others=True``: each file is moved into ``dest`` atomically (:func:`move_files_into`) and
    entries of ``dest`` that ``staged`` lacks are kept. ``staged`` is gone afterwards. Returns ``dest``.
    """
    staged, dest = Path(staged), Path(dest)
    _fsync_tree(staged)
    if keep_others:
        move_files_into(staged, dest)
        return dest
    aside = dest.with_name(f"{_ASIDE_PREFIX}{dest.name}")
    if aside.exists():  # left by an install killed between its renames, or somebody else's folder
        if not is_owned(aside, "aside"):
            raise FileExistsError(f"{aside} is in the way of replacing {dest} and was not left there by robobert: "
                                  f"move or remove it")
        shutil.rmtree(aside)
    if dest.exists():
        aside.mkdir()
        mark_owned(aside, "aside")  # before the old folder goes in: a later install knows it may remove it
        os.replace(dest, aside / dest.name)
    os.replace(staged, dest)
    _fsync_dir(dest.parent)
    shutil.rmtree(aside, ignore_errors=True)
    return dest


@contextlib.contextmanager
def writing_folder(dest: str | Path, *, keep_others: bool = False) -> Iterator[Path]:
    """``with writing_folder(dest) as tmp: <write into tmp>``: :func:`staging_folder`, then, when the block
    ends without an error, :func:`install_folder` (an error leaves ``dest`` as it was)."""
    tmp = staging_folder(dest)
    yield tmp
    install_folder(tmp, dest, keep_others=keep_others)


def copy_folder(src: str | Path, dest: str | Path, *, keep_others: bool = False) -> Path:
    """Copy the folder ``src`` to ``dest`` through :func:`writing_folder` (``dest`` complete or untouched)."""
    with writing_folder(dest, keep_others=keep_others) as tmp:
        shutil.copytree(src, tmp, dirs_exist_ok=True)
    return Path(dest)


def mark_owned(folder: str | Path, kind: str) -> None:
    """Write the marker that says ``folder`` was created by robobert for ``kind`` (e.g. "convert-partial")."""
    atomic_write_json(Path(folder) / MARKER, {"written_by": "robobert", "kind": kind})


def is_owned(folder: str | Path, kind: str) -> bool:
    """Whether ``folder`` carries robobert's marker for ``kind``."""
    try:
        data = json.loads((Path(folder) / MARKER).read_text())
    except (OSError, ValueError):
        return False
    return isinstance(data, dict) and data.get("written_by") == "robobert" and data.get("kind") == kind


def describe_entries(folder: str | Path, limit: int = 8) -> str:
    """``"a, b/, c (+3 more)"``: the entries of ``folder``, for messages that say what would go."""
    names = sorted(p.name + ("/" if p.is_dir() else "") for p in Path(folder).iterdir())
    shown = ", ".join(names[:limit])
    return shown + (f" (+{len(names) - limit} more)" if len(names) > limit else "")


class FolderBusyError(RuntimeError):
    """Another live process holds the lock of the folder."""


class FolderLock:
    """An exclusive advisory lock on ``folder`` (``with FolderLock(run, "training"): ...``).

    With ``wait`` it blocks until free (the meeting point of ranks, :func:`robobert.ranks.folder_lock`).
    Without, taking it fails at once with :class:`FolderBusyError`, naming the holder's process id and command,
    while another live process holds it. A lock file left by a process that died is not held by
    anyone (the kernel drops ``flock`` locks with their process) and is taken over. Platforms without
    ``fcntl`` get no lock.
    """

    def __init__(self, folder: str | Path, what: str, name: str = LOCK_FILE, wait: bool = False) -> None:
        self.folder = Path(folder)
        self.what = what
        self.path = self.folder / name
        self.wait = wait  # block until the holder releases it, instead of failing at once
        self._fd: int | None = None

    def acquire(self) -> "FolderLock":
        try:
            import fcntl
        except ImportError:  # pragma: no cover - Windows
            return self
        self.folder.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX if self.wait else fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                holder = json.loads(os.pread(fd, 4096, 0).decode() or "{}")
            except ValueError:
                holder = {}
            os.close(fd)
            raise FolderBusyError(
                f"{self.folder} is in use by another {holder.get('what', self.what)} process "
                f"(pid {holder.get('pid', '?')}, {holder.get('command', 'unknown command')}); wait for it to "
                "finish or stop it, or use another folder") from None
        info = json.dumps({"pid": os.getpid(), "what": self.what, "command": " ".join(_command_line())})
        os.ftruncate(fd, 0)
        os.pwrite(fd, info.encode(), 0)
        os.fsync(fd)
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor drops the flock; the file stays (harmless)
            self._fd = None

    def __enter__(self) -> "FolderLock":
        return self.acquire()

    def __exit__(self, *exc: Any) -> None:
        self.release()


def _command_line() -> list[str]:
    return [Path(sys.argv[0]).name, *sys.argv[1:]][:12] if sys.argv else []


def finished_run(folder: str | Path) -> tuple[Path, Path] | None:
    """A run folder's ``(run configuration, final policy folder)``: a ``robobert train`` folder holds
    ``RUN_CONFIG`` beside ``policy/``, a quickstart folder ``train/RUN_CONFIG`` beside ``policy/``. None when
    ``folder`` is neither (a bare policy folder, or a run whose final policy is not written yet)."""
    folder = Path(folder)
    config = next((c for c in (folder / RUN_CONFIG, folder / "train" / RUN_CONFIG) if c.is_file()), None)
    return (config, folder / "policy") if config is not None and (folder / "policy").is_dir() else None
