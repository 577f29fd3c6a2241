"""Training samples: To observation frames + T actions cut inside annotated windows.

A sample ending at observation row ``t`` of an annotation window ``[s, e]`` holds observations
``t-To+1 .. t`` and actions ``t-To+1 .. t-To+T`` (docs/contracts.md), with ``s <= t-To+1`` and
``t <= e``. Past ``e``, ``DataConfig.window_end`` decides: ``"pad"`` repeats the action of row
``e`` and sets ``action_is_pad``; ``"drop"`` keeps only samples whose ``T`` actions lie inside the
window.
The validation split holds out whole recording episodes, chosen deterministically from a seed.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np
import torch
from torch.utils.data import Dataset

from robobert.data.config import BOUNDARY_FRAMES, WindowEnd
from robobert.data.labels import label_key, mirror_labels
from robobert.data.language import LanguagePool
from robobert.data.mirror import (MIRROR_ACTION_SIGNS, mirror_actions, mirror_images, mirror_task_map,
                                  mirrored_stats)
from robobert.data.resize import resize_frames, resize_labels
from robobert.data.store import StoredAnnotation
from robobert.task_model import OBJECTS, task_object


class FrameTable(Protocol):
    """Row-addressed per-frame arrays (a :class:`~robobert.data.store.Store`, or a raw source adapter)."""

    cameras: tuple[str, ...]
    annotations: list[StoredAnnotation]
    action_stats: dict[str, np.ndarray]
    proprio_stats: dict[str, np.ndarray]

    def get(self, key: str, start: int, stop: int) -> np.ndarray:
        """Rows ``start .. stop-1`` of per-frame array ``key`` as ``(stop-start, ...)``."""


def window_index(annotations: Sequence[StoredAnnotation], n_obs_steps: int, horizon: int,
                 window_end: WindowEnd) -> np.ndarray:
    """``(M, 2) int64`` of ``(annotation position, observation end row t)`` for every valid sample."""
    if window_end not in ("pad", "drop"):
        raise ValueError(f"window_end must be 'pad' or 'drop', got {window_end!r}")
    rows = []
    for i, a in enumerate(annotations):
        first = a.start + n_obs_steps - 1
        last = a.end if window_end == "pad" else a.end - horizon + n_obs_steps
        if last >= first:
            t = np.arange(first, last + 1, dtype=np.int64)
            rows.append(np.stack([np.full_like(t, i), t], axis=1))
    return np.concatenate(rows) if rows else np.zeros((0, 2), np.int64)


def follows_another(annotations: Sequence[StoredAnnotation]) -> np.ndarray:
    """``(N,) bool``: whether each annotation starts right where another annotation of its recording ends
    (its first row is the row after that one's last): a subtask that begins where another task left the arm,
    as every subtask after a chain's first does."""
    ends = {(a.episode, a.end) for a in annotations}
    return np.array([(a.episode, a.start - 1) in ends for a in annotations], dtype=bool)


def repeat_boundaries(index: np.ndarray, annotations: Sequence[StoredAnnotation], n_obs_steps: int,
                      frames: int, repeats: int) -> np.ndarray:
    """``index`` (:func:`window_index`) with each window whose first observation row lies in the first
    ``frames`` rows of an annotation that :func:`follows_another` listed ``repeats`` times in all (1: as is)."""
    if repeats < 1 or frames < 0:
        raise ValueError(f"boundary repeats must be >= 1 and frames >= 0, got {repeats} and {frames}")
    if repeats == 1 or frames == 0 or len(index) == 0:
        return index
    follows = follows_another(annotations)
    starts = np.array([a.start for a in annotations], dtype=np.int64)
    first_obs = index[:, 1] - (n_obs_steps - 1)
    near = follows[index[:, 0]] & (first_obs - starts[index[:, 0]] < frames)
    return np.concatenate([index] + [index[near]] * (repeats - 1))


def split_by_episode(annotations: Sequence[StoredAnnotation], val_fraction: float, seed: int
                     ) -> tuple[list[int], list[int]]:
    """Positions of the training and validation annotations; whole episodes go to validation.

    ``round(val_fraction * n_episodes)`` episodes (at least one when ``val_fraction > 0``, at most
    ``n_episodes - 1``) are drawn by a ``numpy`` generator seeded with ``seed``.
    """
    episodes = sorted({a.episode for a in annotations})
    if val_fraction <= 0 or len(episodes) < 2:
        return list(range(len(annotations))), []
    n_val = min(len(episodes) - 1, max(1, round(val_fraction * len(episodes))))
    order = np.random.default_rng(seed).permutation(len(episodes))
    val_eps = {episodes[i] for i in order[:n_val]}
    train = [i for i, a in enumerate(annotations) if a.episode not in val_eps]
    val = [i for i, a in enumerate(annotations) if a.episode in val_eps]
    return train, val


class WindowDataset(Dataset):
    """Samples of the training batch layout (docs/contracts.md), one per valid window position.

    Item ``i`` is a dict: ``images`` {camera: ``(To, H, W, 3) uint8``}, ``proprio`` ``(To, P)
    float32`` (when ``use_proprio``), ``actions`` ``(T, A) float32``, ``action_is_pad`` ``(T,) bool``,
    ``instruction`` str (drawn uniformly from the task's pool with torch's RNG, so DataLoader
    worker seeding applies), ``task`` str. ``action_stats`` are the store's (computed at conversion).

    ``image_sizes`` {camera: S}: frames are resized to ``(S, S)`` here (:func:`robobert.data.resize.resize_frames`),
    so the DataLoader's workers do it and the batch arrives at the policy's input size.

    With ``mirror_prob > 0`` a sample is shown in a left-right mirror with that probability
    (``robobert.data.mirror``): images flipped, actions times ``mirror_signs``, ``task`` the mirrored
    task and ``instruction`` drawn from its pool. Tasks whose mirror is not in the pool stay as they are.

    A store with object labels (``frames.objects``, :mod:`robobert.data.labels`) adds ``object_labels``
    {camera: ``(To, K, 3) float32``} (mirrored with the images) and ``target_object`` (``()`` int64: the index
    of the object the task names, :func:`robobert.task_model.task_object`, or -1).
    """

    def __init__(self, frames: FrameTable, annotations: Sequence[StoredAnnotation], pool: LanguagePool,
                 cameras: Sequence[str], n_obs_steps: int, horizon: int, window_end: WindowEnd = "pad",
                 use_proprio: bool = True, proprio_indices: Sequence[int] = (), mirror_prob: float = 0.0,
                 mirror_signs: Sequence[float] = MIRROR_ACTION_SIGNS, image_sizes: dict[str, int] | None = None,
                 boundary_frames: int = BOUNDARY_FRAMES, boundary_repeats: int = 1) -> None:
        missing = [c for c in cameras if c not in frames.cameras]
        if missing:
            raise ValueError(f"cameras {missing} are not in the data (has {list(frames.cameras)})")
        if not 0.0 <= mirror_prob <= 1.0:
            raise ValueError(f"mirror_prob must be in [0, 1], got {mirror_prob}")
        if mirror_prob > 0 and use_proprio:
            raise ValueError("the mirror augmentation does not transform proprioception (joint angles have no "
                             "simple mirror): set DataConfig.use_proprio=False or switch the mirror off")
        self.frames = frames
        self.annotations = list(annotations)
        self.pool = pool
        self.cameras = tuple(cameras)
        self.n_obs_steps = n_obs_steps
        self.horizon = horizon
        self.window_end = window_end
        self.use_proprio = use_proprio
        width = len(frames.proprio_stats["proprio_mean"]) if use_proprio else 0
        if use_proprio and any(not 0 <= i < width for i in proprio_indices):
            raise ValueError(f"proprio_indices {list(proprio_indices)} must lie in [0, {width}): robot_obs has "
                             f"{width} values")
        self.proprio_indices = list(proprio_indices) or list(range(width))
        self.index = repeat_boundaries(window_index(self.annotations, n_obs_steps, horizon, window_end),
                                       self.annotations, n_obs_steps, boundary_frames, boundary_repeats)
        unknown = sorted({a.task for a in self.annotations} - set(pool.tasks))
        if unknown:
            raise ValueError(f"tasks {unknown} have no sentences in the language pool")
        self.mirror_prob = float(mirror_prob)
        self.mirror_signs = tuple(float(v) for v in mirror_signs)
        self.mirror_tasks = mirror_task_map(pool.tasks) if mirror_prob > 0 else {}
        self.image_sizes = dict(image_sizes or {})
        self.objects = tuple(getattr(frames, "objects", ()) or ())
        self._task_objects: dict[str, int] = {}

    @property
    def action_stats(self) -> dict[str, np.ndarray]:
        """The store's action statistics; with the mirror on, those of the actions and their mirror
        images together (see :func:`robobert.data.mirror.mirrored_stats`)."""
        if self.mirror_prob > 0:
            return mirrored_stats(self.frames.action_stats, self.mirror_signs, self.mirror_prob)
        return self.frames.action_stats

    @property
    def proprio_stats(self) -> dict[str, np.ndarray]:
        """``proprio_mean``/``proprio_std`` ``(P,)`` of the frames' ``robot_obs``."""
        return self.frames.proprio_stats

    @property
    def tasks(self) -> tuple[str, ...]:
        return tuple(sorted({a.task for a in self.annotations}))

    def __len__(self) -> int:
        return len(self.index)

    def _target_object(self, task: str) -> int:
        """Index into ``self.objects`` of the object ``task`` names, or -1."""
        if task not in self._task_objects:
            i = task_object(task)
            name = OBJECTS[i] if i >= 0 else None
            self._task_objects[task] = self.objects.index(name) if name in self.objects else -1
        return self._task_objects[task]

    def __getitem__(self, i: int) -> dict:
        if not -len(self) <= i < len(self):
            raise IndexError(f"sample {i} out of range for {len(self)} samples")
        pos, t = (int(v) for v in self.index[i])
        a = self.annotations[pos]
        o0 = t - self.n_obs_steps + 1
        n_real = min(self.horizon, a.end - o0 + 1)
        actions = self.frames.get("actions", o0, o0 + n_real)
        if n_real < self.horizon:
            actions = np.concatenate([actions, np.repeat(actions[-1:], self.horizon - n_real, axis=0)])
        actions = np.ascontiguousarray(actions, dtype=np.float32)
        images = {c: self.frames.get(c, o0, t + 1) for c in self.cameras}
        labels = {c: self.frames.get(label_key(c), o0, t + 1) for c in self.cameras} if self.objects else {}
        if self.image_sizes:  # labels are pixel coordinates: scaled with their images
            labels = {c: resize_labels(x, images[c].shape[1:3], self.image_sizes.get(c)) for c, x in labels.items()}
            images = {c: resize_frames(x, self.image_sizes.get(c)) for c, x in images.items()}
        task = a.task
        if a.task in self.mirror_tasks and float(torch.rand(())) < self.mirror_prob:
            task = self.mirror_tasks[a.task]
            labels = {c: mirror_labels(x, images[c].shape[-2]) for c, x in labels.items()}
            images = {c: mirror_images(x) for c, x in images.items()}
            actions = mirror_actions(actions, self.mirror_signs)
        item = {
            "images": {c: torch.from_numpy(x) for c, x in images.items()},
            "actions": torch.from_numpy(actions),
            "action_is_pad": torch.arange(self.horizon) >= n_real,
            "instruction": self.pool.choose(task, float(torch.rand(()))),
            "task": task,
        }
        if labels:
            item["object_labels"] = {c: torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))
                                     for c, x in labels.items()}
            item["target_object"] = torch.tensor(self._target_object(task), dtype=torch.int64)
        if self.use_proprio:
            proprio = self.frames.get("robot_obs", o0, t + 1)[:, self.proprio_indices]
            item["proprio"] = torch.from_numpy(np.ascontiguousarray(proprio, dtype=np.float32))
        return item
