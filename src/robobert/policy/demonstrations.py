"""What a policy was trained on: the record of its demonstrations, kept in its folder.

Training writes ``demonstrations.json`` into every policy folder it exports (:func:`record_of_store`
on the training store): the camera image sizes of the demonstrations and where they came from. An
evaluation or a policy server reads it back (:func:`load_record`) to render or expect the same
pictures: a frame rendered at 200x200 and resized to 96 by the policy is not the picture a camera
recording at 96 gives. Folders written before the record existed have none (:func:`load_record`
returns None) and keep working with the old defaults.

    {"camera_sizes": {"rgb_static": [96, 96], "rgb_gripper": [84, 84]},
     "store": "store", "source_format": "calvin", "scenes": ["A", "B", "C"], "frames": 12345}
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from robobert.config import Config, ConfigError, require, require_image_size

RECORD_NAME = "demonstrations.json"


@dataclasses.dataclass
class DemoRecord(Config):
    """The settings of a policy's training demonstrations that whoever runs it must match.

    camera_sizes: camera name -> (height, width) of the demonstrations' images.
    store: the training store's folder name (for reference, not a path to follow).
    source_format: the format the store was converted from ("calvin", "lerobot", ...).
    scenes: the scenes (environments) the store holds.
    frames: frames in the store.
    """

    camera_sizes: dict[str, tuple[int, int]] = dataclasses.field(default_factory=dict)
    store: str = ""
    source_format: str = ""
    scenes: list[str] = dataclasses.field(default_factory=list)
    frames: int = 0

    def validate(self) -> None:
        for cam, size in self.camera_sizes.items():
            require_image_size(f"camera_sizes[{cam!r}]", size)
        require(self.frames >= 0, f"frames must be >= 0, got {self.frames}")

    def size_of(self, camera: str) -> tuple[int, int] | None:
        """(height, width) of ``camera``'s demonstration images, None when the record lacks the camera."""
        size = self.camera_sizes.get(camera)
        return None if size is None else (int(size[0]), int(size[1]))


def record_of_store(store: Any) -> DemoRecord:
    """The record of a :class:`robobert.data.Store` (or any frame table with ``cameras`` and ``get``): its
    cameras' image sizes (read from its first frame) and, for a store, its source."""
    sizes = {}
    for cam in store.cameras:
        shape = tuple(np.asarray(store.get(cam, 0, 1)).shape)
        if len(shape) == 4:  # (1, H, W, C) images; depth maps and other arrays are not cameras
            sizes[cam] = (int(shape[1]), int(shape[2]))
    manifest = getattr(store, "manifest", None) or {}
    source = manifest.get("source") or {}
    scenes = source.get("scenes") or list(manifest.get("scenes") or {})  # asked for, else the store's own
    path = getattr(store, "path", None)
    return DemoRecord(camera_sizes=sizes, store=Path(path).name if path else "",
                      source_format=str(source.get("format", "")), scenes=[str(s) for s in scenes],
                      frames=int(getattr(store, "n_frames", 0) or 0))


def save_record(record: DemoRecord, folder: str | Path) -> Path:
    path = Path(folder) / RECORD_NAME
    record.save(path)
    return path


def load_record(folder: str | Path) -> DemoRecord | None:
    """The record in a policy folder; None for a folder written without one. A damaged record is an error
    (:class:`~robobert.config.ConfigError` naming the file) rather than silently ignored."""
    path = Path(folder) / RECORD_NAME
    if not path.is_file():
        return None
    try:
        return DemoRecord.load(path)
    except (ConfigError, json.JSONDecodeError) as e:
        raise ConfigError(f"{path} is not a valid record of the demonstrations: {e}") from e


@dataclasses.dataclass
class CameraSizes:
    """The outcome of :func:`resolve_camera_sizes`: camera -> (H, W) to use (cameras with neither a given
    size, a recorded one nor a fallback are left out), one-line notes of where the sizes came from, and one
    warning per given size that differs from the demonstrations'."""

    sizes: dict[str, tuple[int, int]]
    notes: list[str] = dataclasses.field(default_factory=list)
    warnings: list[str] = dataclasses.field(default_factory=list)


def _hw(size: tuple[int, int]) -> str:
    return f"{size[0]}x{size[1]}"


def resolve_camera_sizes(record: DemoRecord | None, cameras: list[str] | tuple[str, ...],
                         given: Mapping[str, tuple[int, int] | None], *, where: str = "the checkpoint",
                         fallback: Mapping[str, tuple[int, int]] | None = None,
                         options: Mapping[str, str] | None = None, fallback_label: str = "the defaults"
                         ) -> CameraSizes:
    """The image size of each camera: the one ``given`` (a warning when the demonstrations had another),
    else the demonstrations' (noted), else ``fallback``'s (noted: the record is missing).

    Args:
        record: the policy folder's record (:func:`load_record`), None when it has none.
        cameras: the cameras to size.
        given: camera -> the size asked for (None or absent: not asked).
        where: the checkpoint's name in the messages.
        fallback: camera -> size when neither is known (e.g. CALVIN's 200x200 and 84x84).
        options: camera -> the command-line option that sets its size, named in the messages.
        fallback_label: what the fallback sizes are, in the note ("CALVIN's").
    """
    options = options or {}
    out = CameraSizes({})
    picked, fallen, unknown = [], [], []
    for cam in cameras:
        demo = record.size_of(cam) if record is not None else None
        asked = given.get(cam)
        option = options.get(cam, "the size option")
        if asked is not None:
            asked = (int(asked[0]), int(asked[1]))
            out.sizes[cam] = asked
            if demo is not None and demo != asked:
                out.warnings.append(
                    f"{cam} at {_hw(asked)}, but {where} was trained on {_hw(demo)} demonstrations: the policy gets "
                    f"other pictures than it learned from (leave {option} out to use {_hw(demo)})")
        elif demo is not None:
            out.sizes[cam] = demo
            picked.append(f"{cam} {_hw(demo)}")
        elif fallback is not None and cam in fallback:
            out.sizes[cam] = tuple(fallback[cam])
            fallen.append(cam)
        else:
            unknown.append(cam)
    if picked:
        out.notes.append(f"camera sizes of {where}'s demonstrations: {', '.join(picked)}")
    why = ("has no record of its demonstrations' camera sizes (trained before it was kept)" if record is None
           else "records no demonstration size for")
    if fallen:
        sizes = ", ".join(f"{c} {_hw(out.sizes[c])}" for c in fallen)
        out.notes.append(f"{where} {why}{'' if record is None else ' ' + ', '.join(fallen)}: {sizes} "
                         f"({fallback_label}); give {' / '.join(options.get(c, c) for c in fallen)} if its "
                         f"demonstrations were recorded at other sizes")
    if unknown:
        out.notes.append(f"{where} {why}{'' if record is None else ' ' + ', '.join(unknown)}: "
                         f"image sizes of {', '.join(unknown)} are not checked")
    return out
