"""Evaluation settings that must match the demonstrations, taken from the checkpoint.

A policy folder written by training holds ``demonstrations.json`` (:mod:`robobert.policy.demonstrations`):
the camera sizes its demonstrations were recorded at. The play table renders its cameras at those
sizes unless told otherwise (:func:`checkpoint_camera_sizes`); told otherwise, the run goes ahead with
a warning, since a frame rendered at 200x200 and resized to 96 by the policy is not the picture the
demonstrations' 96x96 camera gave. A folder without the record (trained before it was kept) falls
back to CALVIN's sizes, 200x200 and 84x84, and says so.
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping

from robobert.policy.demonstrations import CameraSizes, load_record, resolve_camera_sizes

# the play table's cameras and the EvalConfig fields (and options) that size them
CAMERA_FIELDS: dict[str, str] = {"rgb_static": "static_size", "rgb_gripper": "gripper_size"}
OPTIONS: dict[str, str] = {"rgb_static": "--static-size", "rgb_gripper": "--gripper-size"}
FALLBACK_SIZES: dict[str, tuple[int, int]] = {"static_size": (200, 200), "gripper_size": (84, 84)}  # CALVIN's


def checkpoint_camera_sizes(checkpoint: str | Path | None, given: Mapping[str, tuple[int, int] | None]
                            ) -> CameraSizes:
    """The play-table camera sizes of an evaluation, by EvalConfig field ("static_size", "gripper_size").

    ``given``: field -> the size asked for (None: not asked). ``checkpoint``: the policy folder (None: no
    checkpoint, e.g. the scripted experts: the given sizes or CALVIN's, without notes).
    """
    record = load_record(checkpoint) if checkpoint is not None else None
    fallback = {cam: FALLBACK_SIZES[name] for cam, name in CAMERA_FIELDS.items()}
    by_cam = {cam: given.get(name) for cam, name in CAMERA_FIELDS.items()}
    if checkpoint is None:
        return CameraSizes({name: tuple(by_cam[cam] or fallback[cam]) for cam, name in CAMERA_FIELDS.items()})
    resolved = resolve_camera_sizes(record, tuple(CAMERA_FIELDS), by_cam, where=Path(checkpoint).name,
                                    fallback=fallback, options=OPTIONS, fallback_label="CALVIN's")
    return CameraSizes({CAMERA_FIELDS[cam]: size for cam, size in resolved.sizes.items()}, resolved.notes,
                       resolved.warnings)
