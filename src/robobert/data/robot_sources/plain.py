"""A folder of per-episode ``.npz`` / ``.h5`` files (format ``plain``) as a converter source.

One file per episode, taken in file-name order. Each holds:

* one ``(N, H, W, 3)`` uint8 array per camera (any key; all such arrays count as cameras unless
  ``--camera`` picks some, HDF5 paths such as ``observations/images/cam_high`` included);
* ``actions`` ``(N, A)`` float (another key with ``--action-key``);
* optionally ``proprio`` or ``robot_obs`` ``(N, P)`` float (``--proprio-key``);
* the task sentence as ``instruction`` (or ``language`` / ``task``): a 0-d string array in npz, a
  string dataset or a file attribute in HDF5 (or one ``--task`` for every file).

Pickled npz members are refused.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np

from robobert._optional import require_module
from robobert.data.npz import read_npz_array
from robobert.data.robot_sources.base import (EpisodeRef, RobotDataError, RobotEpisode, RobotSource,
                                              make_episode)

PLAIN_SUFFIXES = (".npz", ".h5", ".hdf5")
SENTENCE_KEYS = ("instruction", "language", "task")


def _as_text(value: Any, where: str) -> str:
    value = np.asarray(value)
    if value.size != 1:
        raise RobotDataError(f"{where} must hold one sentence, got shape {value.shape}")
    item = value.reshape(()).item()
    if isinstance(item, bytes):
        item = item.decode("utf-8", errors="replace")
    if not isinstance(item, str):
        raise RobotDataError(f"{where} must be a string, got {type(item).__name__}")
    return item


class _EpisodeFile:
    """Lazy access to the arrays of one npz or HDF5 episode file (a context manager)."""

    def __init__(self, path: Path):
        self.path = path
        self._h5 = None
        self._npz = None
        try:
            if path.suffix.lower() == ".npz":
                self._npz = np.load(path, allow_pickle=False)
            else:
                h5py = require_module("h5py", "test", "reading HDF5 episode files")
                self._h5 = h5py.File(path, "r")
        except Exception as e:
            raise RobotDataError(f"{path}: not a readable {path.suffix} file ({type(e).__name__}: {e})") from None

    def __enter__(self) -> "_EpisodeFile":
        return self

    def __exit__(self, *exc: Any) -> None:
        (self._npz or self._h5).close()

    def keys(self) -> list[str]:
        if self._npz is not None:
            return list(self._npz.files)
        names: list[str] = []
        import h5py

        self._h5.visititems(lambda n, o: names.append(n) if isinstance(o, h5py.Dataset) else None)
        return names

    def shape(self, key: str) -> tuple[int, ...]:
        return tuple(self._h5[key].shape) if self._h5 is not None else tuple(self.get(key).shape)

    def dtype(self, key: str) -> np.dtype:
        return self._h5[key].dtype if self._h5 is not None else self.get(key).dtype

    def get(self, key: str) -> np.ndarray:
        try:
            return np.asarray(read_npz_array(self._npz, key) if self._npz is not None else self._h5[key][()])
        except ValueError as e:  # npz member stored as a pickle
            raise RobotDataError(f"{self.path}: array {key!r} is a pickled object, which is refused ({e})") from None
        except Exception as e:
            raise RobotDataError(f"{self.path}: array {key!r} cannot be read ({type(e).__name__}: {e})") from None

    def sentence(self) -> str:
        keys = set(self.keys())
        for key in SENTENCE_KEYS:
            if key in keys:
                return _as_text(self.get(key), f"{self.path}: {key!r}")
            if self._h5 is not None and key in self._h5.attrs:
                return _as_text(self._h5.attrs[key], f"{self.path}: attribute {key!r}")
        return ""


class PlainEpisodesSource(RobotSource):
    """Episodes of a folder of per-episode ``.npz`` / ``.h5`` files (sorted by file name)."""

    format_name = "plain"

    def _index(self) -> list[EpisodeRef]:
        if not self.path.is_dir():
            raise RobotDataError(f"plain episode folder not found: {self.path}")
        files = sorted(p for p in self.path.iterdir() if p.suffix.lower() in PLAIN_SUFFIXES)
        if not files:
            raise RobotDataError(f"{self.path}: no episode file ({', '.join(PLAIN_SUFFIXES)}) found")
        self.action_key = self.opts.action_key or "actions"
        refs = []
        for f in files:
            with _EpisodeFile(f) as ef:
                if self.action_key not in ef.keys():
                    raise RobotDataError(f"{f}: no {self.action_key!r} array; arrays: {sorted(ef.keys())}")
                shape = ef.shape(self.action_key)
                if len(shape) not in (1, 2):
                    raise RobotDataError(f"{f}: {self.action_key!r} must be (N, A), got shape {shape}")
                refs.append(EpisodeRef(f, int(shape[0]), self.opts.task or ef.sentence(), f.name))
        return refs

    def _load(self, ref: EpisodeRef) -> RobotEpisode:
        path: Path = ref.locator
        with _EpisodeFile(path) as ef:
            keys = ef.keys()
            if self.opts.cameras:
                for key in self.opts.cameras:
                    if key not in keys:
                        raise RobotDataError(f"{path}: camera key {key!r} not found; arrays: {sorted(keys)}")
                cams = self.opts.cameras
            else:
                cams = {k: k.split("/")[-1] for k in keys
                        if len(ef.shape(k)) == 4 and ef.shape(k)[-1] == 3 and ef.dtype(k) == np.uint8}
            pk = self.opts.proprio_key
            if pk == "auto":
                pk = next((k for k in ("proprio", "robot_obs") if k in keys), "")
            if pk and pk not in keys:
                raise RobotDataError(f"{path}: proprio key {pk!r} not found; arrays: {sorted(keys)}")
            images = {cam: ef.get(key) for key, cam in cams.items()}
            return make_episode(images, ef.get(self.action_key), ef.get(pk) if pk else None, ref.sentence,
                                str(path), self.opts)


_CALVIN_FRAME = re.compile(r"episode_\d{7}\.npz")


def is_plain_folder(path: Path) -> bool:
    """A folder of episode files that is neither a LeRobot dataset nor CALVIN's one-npz-per-frame layout."""
    path = Path(path)
    if not path.is_dir() or (path / "meta" / "info.json").is_file() or (path / "ep_start_end_ids.npy").is_file():
        return False
    files = [p.name for p in path.iterdir() if p.suffix.lower() in PLAIN_SUFFIXES]
    return bool(files) and not all(_CALVIN_FRAME.fullmatch(f) for f in files)
