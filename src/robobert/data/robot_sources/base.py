"""What every robot-demonstration source shares: options, the episode record, and a converter
:class:`~robobert.data.sources.Source` built from an episode index with a small decode cache."""

from __future__ import annotations

import abc
import bisect
import collections
import dataclasses
import re
import threading
from pathlib import Path
from typing import Any, Iterable, Iterator

import numpy as np

from robobert.config import Config, ConfigError, require
from robobert.data.sources import Annotation, DataError, FrameSpec, Source


class RobotDataError(DataError):
    """A robot dataset that cannot be read: missing file, wrong layout, bad shapes or values."""


@dataclasses.dataclass
class RobotSourceOptions(Config):
    """How a robot dataset maps onto the store.

    cameras: source key -> camera name in the store (``{"observation.images.top": "rgb_static"}``);
        empty: every image/video feature (LeRobot) or every ``(N, H, W, 3)`` uint8 array (plain), named
        after the key's last part (``observation.images.top`` -> ``top``).
    action_key: the actions' key ("" = the format's default: ``action`` in LeRobot, ``actions`` in plain).
    proprio_key: the proprioception's key, stored as ``robot_obs``; "auto" takes ``observation.state``
        (LeRobot) or ``proprio`` / ``robot_obs`` (plain) when present; "" leaves it out.
    task: one task sentence for every episode, replacing the dataset's own.
    image_size: store camera name -> (H, W) to resize its frames to (bilinear); none by default.
    """

    cameras: dict[str, str] = dataclasses.field(default_factory=dict)
    action_key: str = ""
    proprio_key: str = "auto"
    task: str | None = None
    image_size: dict[str, tuple[int, int]] = dataclasses.field(default_factory=dict)

    def validate(self) -> None:
        names = list(self.cameras.values())
        require(len(set(names)) == len(names), f"two source keys map onto the same camera: {self.cameras}")
        for name in names:
            require(bool(re.fullmatch(r"[A-Za-z0-9_.-]+", name)), f"camera name {name!r} must match [A-Za-z0-9_.-]+")
        for cam, hw in self.image_size.items():
            require(len(hw) == 2 and all(8 <= int(v) <= 4096 for v in hw),
                    f"image_size[{cam!r}] must be (H, W) with sides in 8..4096, got {hw}")
        require(self.task is None or bool(self.task.strip()), "task must be a non-empty sentence")

    @staticmethod
    def parse_camera_args(items: Iterable[str] | None) -> dict[str, str]:
        """``["observation.images.top=rgb_static", ...]`` -> mapping (``--camera``)."""
        out: dict[str, str] = {}
        for item in items or []:
            key, sep, name = item.rpartition("=")
            if not sep or not key or not name:
                raise ConfigError(f"--camera expects SOURCE_KEY=CAMERA_NAME, got {item!r}")
            out[key] = name
        return out

    @staticmethod
    def parse_size_args(items: Iterable[str] | None) -> dict[str, tuple[int, int]]:
        """``["rgb_static=200x200"]`` -> ``{"rgb_static": (200, 200)}`` (``--image-size``, H x W)."""
        out: dict[str, tuple[int, int]] = {}
        for item in items or []:
            m = re.fullmatch(r"(.+)=(\d+)x(\d+)", item)
            if not m:
                raise ConfigError(f"--image-size expects CAMERA=HxW, got {item!r}")
            out[m.group(1)] = (int(m.group(2)), int(m.group(3)))
        return out


@dataclasses.dataclass
class RobotEpisode:
    """One recorded demonstration.

    images: camera -> ``(N, H, W, 3)`` uint8; actions: ``(N, A)`` float32; proprio: ``(N, P)`` float32
    or None; instruction: the task sentence; name: where it came from (for messages).
    """

    images: dict[str, np.ndarray]
    actions: np.ndarray
    proprio: np.ndarray | None
    instruction: str
    name: str

    @property
    def num_frames(self) -> int:
        return int(self.actions.shape[0])


@dataclasses.dataclass(frozen=True)
class EpisodeRef:
    """An entry of a source's episode index: how to load it, its length and its task sentence."""

    locator: Any
    length: int
    sentence: str
    name: str


def task_name(sentence: str) -> str:
    """A task name for a free sentence: its lower-case words joined by ``_`` (``Open the drawer.`` ->
    ``open_the_drawer``), so the "standard" language pool gives the sentence back."""
    words = re.findall(r"[a-z0-9]+", sentence.lower())
    if not words:
        raise RobotDataError(f"task sentence {sentence!r} has no word to name the task by")
    return "_".join(words)


def resize_frames(frames: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """``(N, H, W, 3)`` uint8 -> ``(N, h, w, 3)`` (bilinear, Pillow)."""
    from PIL import Image

    h, w = int(hw[0]), int(hw[1])
    if frames.shape[1:3] == (h, w):
        return frames
    return np.stack([np.asarray(Image.fromarray(f).resize((w, h), Image.BILINEAR)) for f in frames])


def make_episode(images: dict[str, Any], actions: Any, proprio: Any, instruction: str, name: str,
                 opts: RobotSourceOptions) -> RobotEpisode:
    """Check shapes, dtypes and values of one episode's arrays, resize its frames, build it."""
    actions = np.asarray(actions)
    if actions.ndim == 1:
        actions = actions[:, None]
    if actions.ndim != 2 or actions.dtype.kind not in "fiu":
        raise RobotDataError(f"{name}: actions must be a numeric (N, A) array, got {actions.dtype} {actions.shape}")
    actions = actions.astype(np.float32)
    n = actions.shape[0]
    if n < 1:
        raise RobotDataError(f"{name}: episode has no frame")
    if not np.isfinite(actions).all():
        raise RobotDataError(f"{name}: actions contain NaN or infinite values")
    if proprio is not None:
        proprio = np.asarray(proprio)
        proprio = proprio[:, None] if proprio.ndim == 1 else proprio
        if proprio.ndim != 2 or proprio.shape[0] != n or proprio.dtype.kind not in "fiu":
            raise RobotDataError(f"{name}: proprio must be numeric (N={n}, P), got {proprio.dtype} {proprio.shape}")
        proprio = proprio.astype(np.float32)
        if not np.isfinite(proprio).all():
            raise RobotDataError(f"{name}: proprio contains NaN or infinite values")
    if not images:
        raise RobotDataError(f"{name}: no camera found (map one with --camera KEY=NAME)")
    out = {}
    for cam, frames in images.items():
        frames = np.asarray(frames)
        if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
            raise RobotDataError(f"{name}: camera {cam!r} must be (N, H, W, 3) uint8, got {frames.dtype} {frames.shape}")
        if frames.shape[0] != n:
            raise RobotDataError(f"{name}: camera {cam!r} has {frames.shape[0]} frames but there are {n} actions")
        if cam in opts.image_size:
            frames = resize_frames(frames, opts.image_size[cam])
        out[cam] = np.ascontiguousarray(frames)
    instruction = (opts.task or instruction or "").strip()
    if not instruction:
        raise RobotDataError(f"{name}: no task sentence in the data; give one with --task")
    return RobotEpisode(out, actions, proprio, instruction, name)


class RobotSource(Source):
    """A converter source over whole robot episodes.

    Subclasses list their episodes (:meth:`_index`, cheap: lengths and sentences only) and load one
    (:meth:`_load`). Episode ``k`` occupies frame ids ``offset_k .. offset_k + length_k - 1`` and is one
    annotation window, its task the sentence's :func:`task_name`. Decoded episodes are cached (the
    two most recent), so the converter's frame-by-frame reads decode each episode once.
    """

    format_name = ""

    def __init__(self, path: str | Path, options: RobotSourceOptions | None = None, **kwargs: Any) -> None:
        super().__init__(path)
        if options is None:
            options = RobotSourceOptions(**kwargs)
        elif kwargs:
            raise TypeError(f"pass either options or keyword options, not both: {sorted(kwargs)}")
        self.opts = options
        self.refs: list[EpisodeRef] = self._index()
        if not self.refs:
            raise RobotDataError(f"{self.path}: holds no episode")
        self.offsets = np.cumsum([0] + [r.length for r in self.refs]).tolist()
        self._cache: collections.OrderedDict[int, RobotEpisode] = collections.OrderedDict()
        self._lock = threading.Lock()
        self._spec: dict[str, FrameSpec] | None = None

    # -- what subclasses provide ---------------------------------------------------------------
    @abc.abstractmethod
    def _index(self) -> list[EpisodeRef]:
        """The episodes in order, without decoding images."""

    @abc.abstractmethod
    def _load(self, ref: EpisodeRef) -> RobotEpisode:
        """Decode one episode (through :func:`make_episode`)."""

    # -- Source --------------------------------------------------------------------------------
    def episode(self, k: int) -> RobotEpisode:
        """Episode ``k``, decoded (cached)."""
        with self._lock:
            if k in self._cache:
                self._cache.move_to_end(k)
                return self._cache[k]
            ep = self._load(self.refs[k])
            if ep.num_frames != self.refs[k].length:
                raise RobotDataError(f"{ep.name}: decoded {ep.num_frames} frames, its index said {self.refs[k].length}")
            self._cache[k] = ep
            while len(self._cache) > 2:
                self._cache.popitem(last=False)
            return ep

    def iter_episodes(self) -> Iterator[RobotEpisode]:
        for k in range(len(self.refs)):
            yield self.episode(k)

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(self.episode(0).images)

    def frame_spec(self) -> dict[str, FrameSpec]:
        if self._spec is None:
            ep = self.episode(0)
            spec = {cam: FrameSpec(tuple(v.shape[1:]), "|u1") for cam, v in ep.images.items()}
            spec["actions"] = FrameSpec((ep.actions.shape[1],), "float32")
            if ep.proprio is not None:
                spec["robot_obs"] = FrameSpec((ep.proprio.shape[1],), "float32")
            self._spec = spec
        return self._spec

    def episodes(self) -> list[tuple[int, int]]:
        return [(self.offsets[k], self.offsets[k + 1] - 1) for k in range(len(self.refs))]

    def annotations(self) -> list[Annotation]:
        out = []
        for k, ref in enumerate(self.refs):
            sentence = (self.opts.task or ref.sentence).strip()
            if not sentence:
                raise RobotDataError(f"{ref.name}: no task sentence in the data; give one with --task")
            out.append(Annotation(self.offsets[k], self.offsets[k + 1] - 1, task_name(sentence), sentence))
        return out

    def read_frame(self, frame_id: int) -> dict[str, np.ndarray]:
        if not 0 <= frame_id < self.offsets[-1]:
            raise RobotDataError(f"{self.path}: frame id {frame_id} out of range 0..{self.offsets[-1] - 1}")
        k = bisect.bisect_right(self.offsets, frame_id) - 1
        ep = self.episode(k)
        j = frame_id - self.offsets[k]
        frame = {cam: v[j] for cam, v in ep.images.items()}
        frame["actions"] = ep.actions[j]
        if ep.proprio is not None:
            frame["robot_obs"] = ep.proprio[j]
        self.check_frame(frame_id, frame, ep.name)
        return frame

    def fingerprint(self) -> str:
        parts = [self.format_name, str(self.path.resolve()), repr(self.opts.to_dict())]
        for ref in self.refs:
            parts.append(f"{ref.name}:{ref.length}")
        for f in sorted(p for p in self.path.rglob("*") if p.is_file()):
            st = f.stat()
            parts.append(f"{f.relative_to(self.path)}:{st.st_size}:{st.st_mtime_ns}")
        return "|".join(parts)
