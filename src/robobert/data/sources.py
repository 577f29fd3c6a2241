"""The source abstraction of the converter: recorded demonstrations in some on-disk format.

A *source* exposes frames addressed by integer frame ids, the recording episodes (contiguous id
ranges), the annotation windows (start, end, task, sentence) and optionally the scene of each
frame. ``robobert convert`` reads any registered source; formats register themselves with
:func:`register_source` and are found by :func:`detect_source` (the protocol is documented in
docs/contracts.md, "Sources").
"""

from __future__ import annotations

import abc
import dataclasses
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

import numpy as np


class DataError(ValueError):
    """A dataset file is missing, corrupt or inconsistent. The message names the file."""


@dataclasses.dataclass(frozen=True)
class Annotation:
    """One language-annotated window: frames ``start .. end`` (inclusive) show ``task``."""

    start: int
    end: int
    task: str
    sentence: str


@dataclasses.dataclass(frozen=True)
class FrameSpec:
    """Shape and dtype of one per-frame array of a source (without the frame axis)."""

    shape: tuple[int, ...]
    dtype: str


class Source(abc.ABC):
    """Recorded demonstrations: frames by id, episodes, annotations, scenes.

    Frame dicts hold the standard keys: one ``(H, W, 3) uint8`` image per camera name, ``actions``
    ``(A,) float32`` (relative actions, CALVIN's ``rel_actions``), ``robot_obs`` ``(P,) float32`` and
    optionally ``scene_obs`` ``(S,) float32``.
    """

    format_name: str = ""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

    @property
    @abc.abstractmethod
    def cameras(self) -> tuple[str, ...]:
        """Camera names, in store order."""

    @abc.abstractmethod
    def frame_spec(self) -> dict[str, FrameSpec]:
        """Every per-frame key with its shape and dtype (all frames must agree)."""

    @abc.abstractmethod
    def episodes(self) -> list[tuple[int, int]]:
        """Inclusive ``(start, end)`` frame-id ranges of contiguous recordings, sorted."""

    @abc.abstractmethod
    def annotations(self) -> list[Annotation]:
        """Annotation windows (each inside one episode)."""

    def scenes(self) -> dict[str, tuple[int, int]] | None:
        """Scene name -> inclusive ``(first, last)`` frame id, or None when the source has one scene."""
        return None

    @abc.abstractmethod
    def read_frame(self, frame_id: int) -> dict[str, np.ndarray]:
        """The frame's arrays, keyed as in :meth:`frame_spec`. Raises :class:`DataError` naming the file."""

    def iter_frames(self, frame_ids: Iterable[int]) -> Iterator[tuple[int, dict[str, np.ndarray]]]:
        """``(frame_id, frame)`` for each id in order; sources with sequential decoding override it."""
        for i in frame_ids:
            yield int(i), self.read_frame(int(i))

    def label_objects(self) -> tuple[str, ...] | None:
        """Names of the objects whose image positions the frames carry as ``labels_<camera>`` arrays
        (:mod:`robobert.data.labels`), or None when the source has no object labels."""
        return None

    def fingerprint(self) -> str:
        """A string that changes when the source's content listing changes (used to resume safely)."""
        return f"{self.format_name}:{self.path.resolve()}"

    def check_frame(self, frame_id: int, frame: dict[str, np.ndarray], where: str) -> None:
        """Raise :class:`DataError` naming ``where`` unless ``frame`` matches :meth:`frame_spec`."""
        spec = self.frame_spec()
        missing = [k for k in spec if k not in frame]
        if missing:
            raise DataError(f"{where}: frame {frame_id} lacks key(s) {missing}")
        for key, s in spec.items():
            a = frame[key]
            if tuple(a.shape) != s.shape:
                raise DataError(f"{where}: frame {frame_id} key '{key}' has shape {tuple(a.shape)}, "
                                f"expected {s.shape} (as in the dataset's first frame)")
            if a.dtype != np.dtype(s.dtype):
                raise DataError(f"{where}: frame {frame_id} key '{key}' has dtype {a.dtype}, expected {s.dtype}")
            if a.dtype.kind == "f" and not np.isfinite(a).all():
                raise DataError(f"{where}: frame {frame_id} key '{key}' contains NaN or infinite values")


def match_scenes(available: dict[str, tuple[int, int]] | None, wanted: tuple[str, ...], where: str
                 ) -> dict[str, tuple[int, int]]:
    """The scenes of ``available`` named by ``wanted`` ("A" matches "calvin_scene_A")."""
    if available is None:
        raise DataError(f"{where}: scenes {list(wanted)} requested but the dataset has no scene_info.npy")
    out = {}
    for w in wanted:
        hits = [n for n in available if n == w or n.endswith(f"_{w}")]
        if len(hits) != 1:
            raise DataError(f"{where}: scene '{w}' matches {hits or 'none'} of {sorted(available)}")
        out[hits[0]] = available[hits[0]]
    return out


@dataclasses.dataclass(frozen=True)
class SourceFormat:
    """A registered format: ``detect(path)`` says whether a folder is in this format, ``open`` reads it."""

    name: str
    detect: Callable[[Path], bool]
    open: Callable[..., Source]
    description: str = ""


_REGISTRY: dict[str, SourceFormat] = {}


def register_source(name: str, detect: Callable[[Path], bool], open: Callable[..., Source],
                    description: str = "") -> None:
    """Register a source format (later registrations of the same name replace earlier ones)."""
    _REGISTRY[name] = SourceFormat(name, detect, open, description)


def source_formats() -> dict[str, SourceFormat]:
    """The registered formats by name (:mod:`robobert.data.formats` registers the built-in ones)."""
    return dict(_REGISTRY)


def detect_source(path: str | Path) -> str:
    """The name of the single registered format that recognises ``path``; raises otherwise."""
    path = Path(path)
    if not path.exists():
        raise DataError(f"source not found: {path}")
    found = [f.name for f in source_formats().values() if f.detect(path)]
    if not found:
        splits = [s for s in ("training", "validation") if (path / s / "ep_start_end_ids.npy").is_file()]
        if splits:
            raise DataError(f"{path}: a CALVIN dataset root; convert one split folder, e.g. {path / splits[0]}")
        raise DataError(f"{path}: not a recognised dataset; known formats: {sorted(_REGISTRY)} "
                        "(a CALVIN split folder holds ep_start_end_ids.npy and episode_XXXXXXX.npz files)")
    if len(found) > 1:
        raise DataError(f"{path}: matches several formats {found}; pass the format explicitly")
    return found[0]


def open_source(path: str | Path, format: str = "auto", **options) -> Source:
    """Open ``path`` with the named format, or the detected one when ``format == "auto"``."""
    formats = source_formats()
    name = detect_source(path) if format == "auto" else format
    if name not in formats:
        raise DataError(f"unknown source format '{name}'; known: {sorted(formats)}")
    return formats[name].open(Path(path), **options)
