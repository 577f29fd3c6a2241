"""Reader of CALVIN's on-disk format (one split folder), also written by the built-in play table.

A split folder holds ``episode_XXXXXXX.npz`` (one compressed npz per frame, 7-digit global index),
``ep_start_end_ids.npy`` (inclusive frame ranges of recordings), ``lang_annotations/auto_lang_ann.npy``
(a pickled dict of annotation windows, sentences and task names) and, for multi-scene splits,
``scene_info.npy`` (scene name -> first/last frame). Only annotated windows are used.
"""

from __future__ import annotations

import hashlib
import zipfile
from pathlib import Path

import numpy as np

from robobert.data.labels import LAYOUT_FILE, CalvinStaticLabeller, RecordedLabels, label_key
from robobert.data.npz import read_npz_array
from robobert.data.pickles import load_pickled_npy
from robobert.data.sources import Annotation, DataError, FrameSpec, Source, register_source

CALVIN_CAMERAS = ("rgb_static", "rgb_gripper")
# store key -> npz key
CALVIN_KEYS = {"rgb_static": "rgb_static", "rgb_gripper": "rgb_gripper", "actions": "rel_actions",
               "robot_obs": "robot_obs", "scene_obs": "scene_obs"}
ANNOTATION_FILE = Path("lang_annotations") / "auto_lang_ann.npy"


def frame_path(root: Path, frame_id: int) -> Path:
    """``root/episode_XXXXXXX.npz`` for a global frame index."""
    return root / f"episode_{frame_id:07d}.npz"


def _load_pickled_dict(path: Path) -> dict:
    obj = load_pickled_npy(path)  # builds only plain values and numpy arrays: no code runs from the file
    if not isinstance(obj, dict):
        raise DataError(f"{path}: expected a pickled dict, got {type(obj).__name__}")
    return obj


def read_annotations(root: Path) -> list[Annotation]:
    """Parse ``lang_annotations/auto_lang_ann.npy`` of a split folder."""
    path = root / ANNOTATION_FILE
    ann = _load_pickled_dict(path)
    try:
        windows = ann["info"]["indx"]
        sentences = ann["language"]["ann"]
        tasks = ann["language"]["task"]
    except (KeyError, TypeError) as e:
        raise DataError(f"{path}: lacks info.indx / language.ann / language.task ({e})") from e
    if not (len(windows) == len(sentences) == len(tasks)):
        raise DataError(f"{path}: {len(windows)} windows, {len(sentences)} sentences and {len(tasks)} tasks differ")
    out = []
    for i, (w, s, t) in enumerate(zip(windows, sentences, tasks)):
        start, end = int(w[0]), int(w[1])
        if end < start:
            raise DataError(f"{path}: annotation {i} has end {end} < start {start}")
        out.append(Annotation(start, end, str(t), str(s)))
    return out


class CalvinSource(Source):
    """One CALVIN split folder (``training/`` or ``validation/``) or a play-table recording.

    ``labels``: derive the object labels of every frame (``labels_<camera>``, :mod:`robobert.data.labels`);
    False: frames carry none."""

    format_name = "calvin"

    def __init__(self, path: str | Path, cameras: tuple[str, ...] = CALVIN_CAMERAS, labels: bool = True) -> None:
        super().__init__(path)
        root = self.path
        if not root.is_dir():
            raise DataError(f"CALVIN split folder not found: {root}")
        ids_path = root / "ep_start_end_ids.npy"
        if not ids_path.is_file():
            raise DataError(f"missing file: {ids_path}")
        try:
            ids = np.load(ids_path, allow_pickle=False)
        except Exception as e:
            raise DataError(f"{ids_path}: cannot be read ({type(e).__name__}: {e})") from e
        ids = np.asarray(ids).reshape(-1, 2) if np.asarray(ids).size % 2 == 0 else None
        if ids is None or ids.size == 0:
            raise DataError(f"{ids_path}: expected an (N, 2) array of inclusive frame ranges")
        self._episodes = sorted((int(a), int(b)) for a, b in ids)
        self._annotations = read_annotations(root)
        self._cameras = tuple(cameras)
        self._spec: dict[str, FrameSpec] | None = None
        scene_path = root / "scene_info.npy"
        self._scenes = None
        if scene_path.is_file():
            raw = _load_pickled_dict(scene_path)
            self._scenes = {str(k): (int(v[0]), int(v[1])) for k, v in raw.items()}
        # play-table recordings: every label; official CALVIN folders: the blocks in the static camera
        self._labeller = None
        if labels:
            recorded = (root / LAYOUT_FILE).is_file()
            self._labeller = RecordedLabels(root, self._cameras) if recorded else CalvinStaticLabeller()

    def label_objects(self) -> tuple[str, ...] | None:
        """The named objects of the ``labels_<camera>`` arrays (unknown ones marked, robobert.data.labels)."""
        return self._labeller.objects if self._labeller is not None else None

    @property
    def cameras(self) -> tuple[str, ...]:
        return self._cameras

    def keys(self) -> dict[str, str]:
        """Store key -> npz key of the arrays read from each frame."""
        keys = {c: c for c in self._cameras}
        keys.update({k: v for k, v in CALVIN_KEYS.items() if k not in CALVIN_CAMERAS})
        return keys

    def episodes(self) -> list[tuple[int, int]]:
        return list(self._episodes)

    def annotations(self) -> list[Annotation]:
        return list(self._annotations)

    def scenes(self) -> dict[str, tuple[int, int]] | None:
        return dict(self._scenes) if self._scenes is not None else None

    def frame_spec(self) -> dict[str, FrameSpec]:
        if self._spec is None:
            if not self._annotations:
                raise DataError(f"{self.path / ANNOTATION_FILE}: no annotation windows")
            first = self._annotations[0].start
            frame = self._read(first)
            self._spec = {k: FrameSpec(tuple(a.shape), a.dtype.str) for k, a in frame.items()}
        return dict(self._spec)

    def _read(self, frame_id: int) -> dict[str, np.ndarray]:
        path = frame_path(self.path, frame_id)
        if not path.is_file():
            raise DataError(f"missing frame file: {path}")
        out = {}
        try:
            with np.load(path, allow_pickle=False) as npz:
                for key, npz_key in self.keys().items():
                    if npz_key not in npz.files:
                        raise DataError(f"{path}: lacks key '{npz_key}' (has {sorted(npz.files)})")
                    out[key] = read_npz_array(npz, npz_key)  # the conversion reads from threads
        except DataError:
            raise
        except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as e:
            raise DataError(f"{path}: corrupt npz ({type(e).__name__}: {e})") from e
        if "actions" in out:
            out["actions"] = out["actions"].astype(np.float32, copy=False)
        if self._labeller is not None and "scene_obs" in out and "robot_obs" in out:
            sizes = {c: tuple(out[c].shape[:2]) for c in self._cameras}
            for cam, lab in self._labeller.labels(frame_id, out["scene_obs"], out["robot_obs"], sizes).items():
                out[label_key(cam)] = lab
        return out

    def read_frame(self, frame_id: int) -> dict[str, np.ndarray]:
        frame = self._read(frame_id)
        self.check_frame(frame_id, frame, str(frame_path(self.path, frame_id)))
        return frame

    def fingerprint(self) -> str:
        """Changes when any file the conversion reads changes: the annotations, every file beside the
        frames (``ep_start_end_ids.npy``, ``scene_info.npy``, the object layout and label files) and every
        frame file inside an annotated window (size and mtime of each); and with the labels option."""
        digest = hashlib.sha256()
        frames = sorted({f for a in self._annotations for f in range(a.start, a.end + 1)})
        beside = sorted(p for p in self.path.iterdir() if p.is_file() and not p.name.startswith("episode_"))
        extra = [self.path / ANNOTATION_FILE, self.path / "scene_info.npy", *beside]
        digest.update(f"labels:{self._labeller is not None}\n".encode())
        for path in [*extra, *(frame_path(self.path, f) for f in frames)]:
            try:
                st = path.stat()
                digest.update(f"{path.name}:{st.st_size}:{st.st_mtime_ns}\n".encode())
            except FileNotFoundError:
                digest.update(f"{path.name}:missing\n".encode())
        return f"calvin:{self.path.resolve()}:{','.join(self._cameras)}:files-{digest.hexdigest()}"


def is_calvin_folder(path: Path) -> bool:
    """A CALVIN split folder has ``ep_start_end_ids.npy`` (and per-frame npz files)."""
    return path.is_dir() and (path / "ep_start_end_ids.npy").is_file()


register_source("calvin", is_calvin_folder, CalvinSource,
                "CALVIN split folder (episode_XXXXXXX.npz per frame); also the play table's recordings")
