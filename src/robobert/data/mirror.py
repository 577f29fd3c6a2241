"""Mirror augmentation: a demonstration seen in a mirror standing on the robot's sagittal plane.

Not one of the paper's augmentations; off by default (``AugmentConfig.mirror``). Reflecting the
world in the plane ``x = 0`` (the robot's left <-> right) turns a demonstration into another valid
one, provided the cameras are symmetric about that plane:

- images: every camera's frames flipped left <-> right (``(To, H, W, 3)`` along ``W``). For a camera
  that stands on the mirror plane looking along it (the play table's static camera) and for a
  camera riding on a symmetric two-finger hand (the gripper camera), the mirrored scene seen from
  the mirrored camera is exactly the flipped image (tested against the play table's cameras);
- relative actions ``(T, 7)``: ``x``, the roll and the yaw increments change sign; ``y``, ``z``,
  the pitch increment and the gripper stay (``MIRROR_ACTION_SIGNS``). The mirror image of a hand
  pose ``R`` that carries the wrist camera to the mirrored place is ``M R D`` (``M = diag(-1, 1, 1)``
  the reflection, ``D = diag(1, -1, 1)`` swapping the two identical fingers), and near CALVIN's
  top-down grasp its Euler XYZ increments are ``(-droll, dpitch, -dyaw)`` (tested);
- the task: "left" and "right" swap in its name (``push_red_block_left`` -> ``push_red_block_right``,
  ``rotate_*_left`` <-> ``rotate_*_right`` since a turn reverses in a mirror), and the instruction is
  drawn from the swapped task's pool.

On the play table, scene B mirrors A's fixture layout and D mirrors C's, so the augmentation shows
the policy the fixtures of A and C at the places B and D have them (the table's colours and the
block sizes stay the training scenes'; the arm in the static image is the flipped arm, which the
real arm's kinematics would not draw exactly). Where a camera does not stand on the robot's plane
(or a setup is not symmetric) a flip is not a valid view and the augmentation should stay off.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence

import numpy as np

MIRROR_ACTION_SIGNS = (-1.0, 1.0, 1.0, -1.0, 1.0, -1.0, 1.0)
"""Sign of each dimension of a CALVIN relative action (dx, dy, dz, droll, dpitch, dyaw, gripper) in the mirror."""


def mirror_task(task: str) -> str:
    """The task a mirrored demonstration of ``task`` shows: ``left`` and ``right`` swapped in its name.

    >>> mirror_task("rotate_red_block_left"), mirror_task("open_drawer")
    ('rotate_red_block_right', 'open_drawer')
    """
    words = re.split(r"([_\s]+)", task)
    return "".join({"left": "right", "right": "left"}.get(w, w) for w in words)


def mirror_images(frames: np.ndarray) -> np.ndarray:
    """``(To, H, W, C)`` -> the same frames flipped left <-> right (a contiguous copy)."""
    if frames.ndim != 4:
        raise ValueError(f"mirror_images expects (To, H, W, C) frames, got shape {frames.shape}")
    return np.ascontiguousarray(frames[:, :, ::-1])


def mirror_actions(actions: np.ndarray, signs: Sequence[float] = MIRROR_ACTION_SIGNS) -> np.ndarray:
    """``(T, A)`` relative actions -> their mirror image (``actions * signs``, a new array)."""
    signs = np.asarray(signs, dtype=np.float32)
    if actions.ndim != 2 or actions.shape[1] != len(signs):
        raise ValueError(f"mirror_actions: actions of shape {actions.shape} do not match {len(signs)} signs")
    return (actions * signs).astype(np.float32, copy=False)


def mirror_task_map(tasks: Iterable[str]) -> dict[str, str]:
    """``{task: mirrored task}`` for the ``tasks`` whose mirror is among ``tasks`` too.

    A task missing from the map has no counterpart in the data (e.g. only ``push_*_left`` was
    recorded); its samples are never mirrored, since no instruction would describe them.
    """
    known = set(tasks)
    return {t: mirror_task(t) for t in sorted(known) if mirror_task(t) in known}


def mirrored_stats(stats: dict[str, np.ndarray], signs: Sequence[float], prob: float) -> dict[str, np.ndarray]:
    """Action statistics of data where each sample is mirrored with probability ``prob``.

    ``min``/``max`` cover the actions and their mirror images (so limits normalisation keeps both
    in [-1, 1]); ``mean``/``std`` (when present) are those of the mixture. Other keys are copied.
    """
    s = np.asarray(signs, dtype=np.float64)
    out = dict(stats)
    lo, hi = np.asarray(stats["min"], np.float64), np.asarray(stats["max"], np.float64)
    out["min"] = np.where(s < 0, np.minimum(lo, -hi), lo).astype(np.float32)
    out["max"] = np.where(s < 0, np.maximum(hi, -lo), hi).astype(np.float32)
    if "mean" in stats:
        mean = np.asarray(stats["mean"], np.float64)
        new_mean = (1.0 - prob) * mean + prob * s * mean
        out["mean"] = new_mean.astype(np.float32)
        if "std" in stats:
            second = np.asarray(stats["std"], np.float64) ** 2 + mean ** 2  # E[x^2] is the same in the mirror
            out["std"] = np.sqrt(np.maximum(second - new_mean ** 2, 0.0)).astype(np.float32)
    return out
