"""Reading grounding frames: labelled still frames for the grounding objective alone (no actions).

A folder written by ``robobert grounding-frames`` (:mod:`robobert.sim.grounding_frames`): ``manifest.json``
(format, objects, cameras, sizes, the settings it was rendered with), per camera ``<camera>.npy`` (``rgb_static.npy``, ...)
``(N, H, W, 3) uint8`` and ``labels_<camera>.npy`` ``(N, K, 3) float32`` (rows ``(x, y, state)`` as in
:mod:`robobert.data.labels`), and ``scene.npy`` ``(N,)``. Training (``train.grounding_frames`` frames per
step, ``data.grounding_frames`` the folder) draws a batch of them beside each action batch; each frame
gets an instruction that names one of its objects, so that the readout of the instruction's object learns
to follow the words, not the place.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from robobert.data.sources import DataError

FRAMES_FORMAT = "robobert-grounding-frames"
FRAMES_VERSION = 1
MANIFEST = "manifest.json"


class GroundingFrames:
    """An opened grounding-frames folder (arrays memory-mapped; bad files raise :class:`DataError`)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        path = self.root / MANIFEST
        if not path.is_file():
            raise DataError(f"{self.root}: no {MANIFEST}; not a grounding-frames folder (robobert grounding-frames)")
        try:
            meta = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise DataError(f"{path}: cannot be read as JSON ({e})") from e
        if not isinstance(meta, dict) or meta.get("format") != FRAMES_FORMAT:
            raise DataError(f"{path}: not a {FRAMES_FORMAT} manifest")
        if meta.get("version") != FRAMES_VERSION:
            raise DataError(f"{path}: version {meta.get('version')}, this robobert reads {FRAMES_VERSION}")
        self.objects = tuple(meta["objects"])
        self.cameras = tuple(meta["cameras"])
        self.sizes = {cam: tuple(meta["sizes"][cam]) for cam in self.cameras}
        self.config = meta.get("config", {})
        self.n = int(meta["n_frames"])
        self.images, self.labels = {}, {}
        for cam in self.cameras:
            self.images[cam] = self._array(cam, (self.n, *self.sizes[cam], 3), np.uint8)
            self.labels[cam] = self._array(f"labels_{cam}", (self.n, len(self.objects), 3), np.float32)

    def _array(self, key: str, shape: tuple[int, ...], dtype: Any) -> np.ndarray:
        file = self.root / f"{key}.npy"
        try:
            arr = np.load(file, mmap_mode="r", allow_pickle=False)
        except (OSError, ValueError) as e:
            raise DataError(f"{file}: cannot be read as an array ({e})") from e
        if arr.shape != shape or arr.dtype != dtype:
            raise DataError(f"{file}: {arr.dtype} {arr.shape}, expected {np.dtype(dtype)} {shape}")
        return arr

    def __len__(self) -> int:
        return self.n

    def check_matches(self, objects: tuple[str, ...], sizes: dict[str, tuple[int, int]]) -> None:
        """Refuse (DataError) frames whose objects or image sizes differ from the training store's."""
        if tuple(objects) != self.objects:
            raise DataError(f"{self.root}: labels objects {list(self.objects)}, the store {list(objects)}")
        for cam, size in sizes.items():
            if cam not in self.sizes:
                raise DataError(f"{self.root}: has no camera {cam!r} (it has {list(self.cameras)})")
            if tuple(size) != self.sizes[cam]:
                raise DataError(f"{self.root}: {cam} frames are {self.sizes[cam]}, the store's {tuple(size)}")

    def batch(self, n: int, rng: np.random.Generator, instructions: dict[int, list[str]],
              cameras: tuple[str, ...], image_sizes: dict[str, int] | None = None, mirror: float = 0.0
              ) -> dict[str, Any]:
        """``n`` random frames as a grounding batch (``To = 1``): ``{"images": {cam: (n, 1, H, W, 3) uint8},
        "object_labels": {cam: (n, 1, K, 3)}, "instruction": [n], "target_object": (n,) long}``.

        ``instructions`` maps an object index to sentences that name it; each frame names one object
        chosen at random among those the static camera sees (``target_object`` -1 and any sentence when
        no object in view has a sentence). ``image_sizes`` {camera: S} resizes frames and labels as the
        training windows are (:mod:`robobert.data.resize`). ``mirror``: each frame is shown flipped left <->
        right with this probability (:mod:`robobert.data.mirror`; the play table's cameras are symmetric about
        the robot's plane), so that every scene's look is seen with its fixtures on both sides."""
        import torch

        from robobert.data.labels import mirror_labels
        from robobert.data.mirror import mirror_images
        from robobert.data.resize import resize_frames, resize_labels

        if not instructions:
            raise ValueError("grounding frames need at least one instruction that names an object")
        rows = np.sort(rng.choice(self.n, size=n, replace=self.n < n))
        labels = {cam: np.asarray(self.labels[cam][rows]) for cam in cameras}
        seen = labels["rgb_static" if "rgb_static" in labels else cameras[0]][..., 2] == 1.0  # before resizing
        named = sorted(instructions)
        sentences, targets = [], []
        for i in range(n):
            choices = [k for k in named if seen[i, k]]
            among = choices or named  # an object in view, else any named one (its target then -1)
            k = among[int(rng.integers(len(among)))]
            pool = instructions[k]
            sentences.append(pool[int(rng.integers(len(pool)))])
            targets.append(k if choices else -1)
        images = {cam: np.array(self.images[cam][rows]) for cam in cameras}
        flip = rng.random(n) < mirror
        if flip.any():
            for cam in cameras:
                images[cam][flip] = mirror_images(images[cam][flip])
                labels[cam][flip] = mirror_labels(labels[cam][flip], images[cam].shape[2])
        for cam, size in (image_sizes or {}).items():
            if cam in images:
                labels[cam] = resize_labels(labels[cam], images[cam].shape[1:3], size)
                images[cam] = resize_frames(images[cam], size)
        return {"images": {cam: torch.from_numpy(np.ascontiguousarray(images[cam]))[:, None] for cam in cameras},
                "object_labels": {cam: torch.from_numpy(labels[cam])[:, None] for cam in cameras},
                "instruction": sentences, "target_object": torch.tensor(targets, dtype=torch.long)}


def instructions_by_object(pool: Any) -> dict[int, list[str]]:
    """From a training :class:`~robobert.data.language.LanguagePool`: object index -> the pool's sentences of
    the tasks that name it (:func:`robobert.task_model.task_object`)."""
    from robobert.task_model import task_object

    out: dict[int, list[str]] = {}
    for task in pool.tasks:
        k = task_object(task)
        if k >= 0:
            out.setdefault(k, []).extend(pool[task])
    return {k: sorted(set(v)) for k, v in out.items()}


class GroundingFrameSampler:
    """Draws the grounding frames of each micro-batch: ``sampler(step, micro, rank)`` -> :meth:`GroundingFrames.batch`
    of ``per_batch`` frames, a pure function of ``(seed, step, micro, rank)`` (a resumed run draws the same)."""

    def __init__(self, frames: GroundingFrames, per_batch: int, instructions: dict[int, list[str]],
                 cameras: tuple[str, ...], image_sizes: dict[str, int] | None = None, seed: int = 0,
                 mirror: float = 0.0) -> None:
        if per_batch < 1:
            raise ValueError(f"per_batch must be >= 1, got {per_batch}")
        self.frames, self.per_batch, self.instructions = frames, per_batch, instructions
        self.cameras, self.image_sizes, self.seed = tuple(cameras), dict(image_sizes or {}), seed
        self.mirror = mirror

    def __call__(self, step: int, micro: int = 0, rank: int = 0) -> dict[str, Any]:
        rng = np.random.default_rng([self.seed, step, micro, rank])
        return self.frames.batch(self.per_batch, rng, self.instructions, self.cameras, self.image_sizes, self.mirror)
