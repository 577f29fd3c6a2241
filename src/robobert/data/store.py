"""The fast store: a folder of contiguous, memory-mapped ``.npy`` arrays and a JSON manifest.

Layout of a store folder (written by :func:`robobert.data.convert.convert`)::

    manifest.json        format, version, cameras, frame count, per-array shape/dtype/sha256,
                         action statistics, episodes, annotations, scenes, source
    rgb_static.npy       (N, H, W, 3) uint8      one array per camera
    rgb_gripper.npy      (N, h, w, 3) uint8
    actions.npy          (N, A) float32          relative actions (CALVIN rel_actions)
    robot_obs.npy        (N, P) float32
    scene_obs.npy        (N, S) float32          when the source has it
    frame_ids.npy        (N,) int64              source frame id of each row
    labels_<camera>.npy  (N, K, 3) float32       object labels (x, y, state) of the manifest's ``objects``,
                                                 when the source has them (robobert.data.labels)

Only frames inside annotated windows are stored; annotation windows are contiguous row ranges.
A folder without a complete manifest, or whose arrays disagree with it, is not a store.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
from pathlib import Path

import numpy as np

from robobert.data.sources import DataError
from robobert.data.stats import proprio_stats, stats_from_json

STORE_FORMAT = "robobert-store"
STORE_VERSION = 1
MANIFEST = "manifest.json"


@dataclasses.dataclass(frozen=True)
class StoredAnnotation:
    """An annotation window as stored: rows ``start .. start+length-1`` of the store."""

    start: int
    length: int
    task: str
    sentence: str
    episode: int
    """Index into the store's episode list (the recording the window comes from)."""
    scene: str | None
    frame_start: int
    """Source frame id of the first row (for reference)."""

    @property
    def end(self) -> int:
        """Last row (inclusive)."""
        return self.start + self.length - 1


def file_sha256(path: Path, block: int = 1 << 22) -> str:
    """SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            data = f.read(block)
            if not data:
                break
            h.update(data)
    return h.hexdigest()


def is_store(path: str | Path) -> bool:
    """True when ``path`` has a manifest of this store format (it may still fail validation)."""
    m = Path(path) / MANIFEST
    if not m.is_file():
        return False
    try:
        return json.loads(m.read_text()).get("format") == STORE_FORMAT
    except (json.JSONDecodeError, OSError):
        return False


class Store:
    """Read access to a converted store; arrays are memory-mapped lazily (safe in DataLoader workers).

    ``Store(path)`` checks the manifest and each array's shape and dtype against it (cheap);
    ``Store(path, verify=True)`` or :meth:`verify` also recomputes the checksums.
    """

    def __init__(self, path: str | Path, verify: bool = False) -> None:
        self.path = Path(path)
        mpath = self.path / MANIFEST
        hint = ""
        if Path(str(self.path) + ".partial").exists():
            hint = " (a conversion into it was interrupted; re-run the same `robobert convert` to resume)"
        if not self.path.is_dir():
            raise DataError(f"store not found: {self.path}{hint}")
        if not mpath.is_file():
            raise DataError(f"{self.path}: not a complete store, {MANIFEST} is missing{hint}")
        try:
            manifest = json.loads(mpath.read_text())
        except json.JSONDecodeError as e:
            raise DataError(f"{mpath}: not valid JSON ({e})") from e
        if manifest.get("format") != STORE_FORMAT or not manifest.get("complete"):
            raise DataError(f"{mpath}: not a complete {STORE_FORMAT} manifest")
        if manifest.get("version") != STORE_VERSION:
            raise DataError(f"{mpath}: store version {manifest.get('version')} is not supported "
                            f"(this code reads version {STORE_VERSION}); convert the dataset again")
        self.manifest = manifest
        self.n_frames = int(manifest["n_frames"])
        self.cameras: tuple[str, ...] = tuple(manifest["cameras"])
        self.objects: tuple[str, ...] = tuple(manifest.get("objects") or ())
        """Named objects of the ``labels_<camera>`` arrays (empty: the store has no object labels)."""
        self.episodes: list[tuple[int, int]] = [tuple(e) for e in manifest["episodes"]]
        try:
            self.annotations = [StoredAnnotation(**a) for a in manifest["annotations"]]
        except TypeError as e:
            raise DataError(f"{mpath}: malformed annotation record ({e})") from e
        for i, a in enumerate(self.annotations):
            if not (0 <= a.start and a.length >= 1 and a.end < self.n_frames and 0 <= a.episode < len(self.episodes)):
                raise DataError(f"{mpath}: annotation {i} (rows {a.start}..{a.end}, episode {a.episode}) lies "
                                f"outside the store's {self.n_frames} frames / {len(self.episodes)} episodes")
        self.action_stats = stats_from_json(manifest["action_stats"])
        self._arrays: dict[str, np.ndarray] = {}
        for key, info in manifest["arrays"].items():
            self._check_array(key, info)
        if verify:
            self.verify()

    @property
    def keys(self) -> tuple[str, ...]:
        return tuple(self.manifest["arrays"])

    def _check_array(self, key: str, info: dict) -> None:
        path = self.path / f"{key}.npy"
        if not path.is_file():
            raise DataError(f"{path}: missing array of the store")
        try:
            arr = np.load(path, mmap_mode="r", allow_pickle=False)
        except ValueError as e:
            raise DataError(f"{path}: not a valid .npy array ({e})") from e
        if list(arr.shape) != list(info["shape"]) or arr.dtype.str != info["dtype"]:
            raise DataError(f"{path}: shape {arr.shape} {arr.dtype.str} disagrees with the manifest "
                            f"({tuple(info['shape'])} {info['dtype']}); the store is damaged, convert again")
        if arr.shape[0] != self.n_frames:
            raise DataError(f"{path}: {arr.shape[0]} rows, the manifest says {self.n_frames} frames")

    def verify(self) -> None:
        """Recompute every array's SHA-256 and compare with the manifest; raise :class:`DataError`."""
        for key, info in self.manifest["arrays"].items():
            path = self.path / f"{key}.npy"
            digest = file_sha256(path)
            if digest != info["sha256"]:
                raise DataError(f"{path}: checksum mismatch (store damaged); convert the dataset again")

    def array(self, key: str) -> np.ndarray:
        """The memory-mapped ``(N, ...)`` array ``key`` (opened on first use in each process)."""
        arr = self._arrays.get(key)
        if arr is None:
            if key not in self.manifest["arrays"]:
                raise KeyError(f"store {self.path} has no array '{key}' (has {list(self.manifest['arrays'])})")
            arr = np.load(self.path / f"{key}.npy", mmap_mode="r", allow_pickle=False)
            self._arrays[key] = arr
        return arr

    @functools.cached_property
    def proprio_stats(self) -> dict[str, np.ndarray]:
        """``proprio_mean``/``proprio_std`` ``(P,)`` of ``robot_obs`` over every frame (read once, on first use)."""
        return proprio_stats(self.array("robot_obs"))

    def get(self, key: str, start: int, stop: int) -> np.ndarray:
        """Rows ``start .. stop-1`` of array ``key``, copied into memory."""
        return np.array(self.array(key)[start:stop])

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_arrays"] = {}  # memmaps are reopened in the receiving process, never pickled whole
        return state

    def __repr__(self) -> str:
        return (f"Store({str(self.path)!r}, frames={self.n_frames}, annotations={len(self.annotations)}, "
                f"cameras={self.cameras})")
