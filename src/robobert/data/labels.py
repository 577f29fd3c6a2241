"""Object labels of a recording: per frame and camera, where each named object is in the image.

Stored as one array per camera, ``labels_<camera>`` ``(N, K, 3) float32``, rows ``(x, y, state)`` for the
objects listed in the store manifest's ``objects`` (:data:`robobert.task_model.OBJECTS`): continuous pixel
coordinates at the stored image resolution (``(0, 0)`` the top-left corner, pixel column ``i`` covering
``[i, i + 1)``) and ``state`` 1 (in view), 0 (known, outside the image or behind the camera) or -1
(unknown: x = y = 0).

Play-table recordings (``robobert collect``) carry them, computed when the split folder is written from
each frame's ``scene_obs`` / ``robot_obs``, the unit's fixture layout and the cameras' matrices
(:mod:`robobert.sim.objects`): ``object_labels_<camera>.npy`` ``(frames, K, 3)`` beside
``object_layout.json`` (the layouts and the object names), files CALVIN readers ignore. An official CALVIN
folder gets what its frames allow (:class:`CalvinStaticLabeller`): the three blocks and the gripper in the
static camera, from their positions in ``scene_obs`` / ``robot_obs`` and the static camera's fixed matrices
(CALVIN's camera configuration); the fixtures' places are constants of the official scene files, not of
the dataset, and the wrist camera's pose needs the official robot's camera link, so those labels are
unknown. A store without labels trains as before.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from robobert.data.sources import DataError
from robobert.task_model import BLOCKS, GRIPPER, OBJECTS

LABEL_PREFIX = "labels_"
IN_VIEW, OUT_OF_VIEW, UNKNOWN = 1.0, 0.0, -1.0
LAYOUT_FILE = "object_layout.json"  # beside a play-table recording's frames: layouts and object names
LAYOUT_FORMAT = "robobert-object-layout"
LABEL_FILE = "object_labels_{camera}.npy"  # (frames, K, 3) per camera, row = global frame index

# CALVIN's static camera (calvin_env's camera configuration: look_from (2.871, -2.167, 2.555), look_at
# (-0.026, -0.030, 0.392), up (0.404, 0.226, 0.886), fov 10, aspect 1, near 0.01, far 10) as PyBullet's
# computeViewMatrix / computeProjectionMatrixFOV give them (16 floats, column-major).
CALVIN_STATIC_VIEW = (0.723244548, -0.030260593, 0.68992877, 0.0, 0.51412338, 0.690610588, -0.508659244, 0.0,
                      -0.461079746, 0.722593546, 0.515037954, 0.0, 0.215266228, -0.263171554, -4.399168968, 1.0)
CALVIN_STATIC_PROJECTION = (11.430051804, 0.0, 0.0, 0.0, 0.0, 11.430051804, 0.0, 0.0, 0.0, 0.0, -1.002002001,
                            -1.0, 0.0, 0.0, -0.020020019, 0.0)


def label_key(camera: str) -> str:
    """The store key of a camera's labels: ``labels_<camera>``."""
    return LABEL_PREFIX + camera


def project(points: np.ndarray, view, proj, size: tuple[int, int]) -> np.ndarray:
    """World points ``(..., 3)`` -> ``(..., 3)`` float32 ``(x, y, in_view)`` through a camera's OpenGL view and
    projection matrices (16 floats each, column-major, as PyBullet gives them): continuous pixel coordinates of
    an image of ``size`` (height, width) and 1.0 where the point lies in front of the camera, between its near
    and far planes and inside the image, else 0.0 (its x, y are still given)."""
    pts = np.asarray(points, np.float64)
    m = np.asarray(proj, np.float64).reshape(4, 4).T @ np.asarray(view, np.float64).reshape(4, 4).T
    hom = np.concatenate([pts, np.ones((*pts.shape[:-1], 1))], axis=-1) @ m.T
    w = hom[..., 3]
    ndc = hom[..., :3] / np.where(np.abs(w) < 1e-9, 1e-9, w)[..., None]
    h, wid = size
    x = (ndc[..., 0] + 1.0) * 0.5 * wid
    y = (1.0 - ndc[..., 1]) * 0.5 * h
    inside = (w > 0) & (np.abs(ndc[..., 2]) <= 1.0) & (x >= 0) & (x <= wid) & (y >= 0) & (y <= h)
    return np.stack([x, y, inside.astype(np.float64)], axis=-1).astype(np.float32)


def mirror_labels(labels: np.ndarray, width: int) -> np.ndarray:
    """Labels ``(..., K, 3)`` of an image ``width`` pixels wide, for its left-right mirror image
    (:func:`robobert.data.mirror.mirror_images`): ``x -> width - x`` where the label is known."""
    out = np.array(labels, dtype=np.float32, copy=True)
    known = out[..., 2] != UNKNOWN
    out[..., 0] = np.where(known, width - out[..., 0], out[..., 0])
    return out


class RecordedLabels:
    """The labels a play-table recording carries (``object_layout.json`` + ``object_labels_<camera>.npy``).

    ``labels(frame_id, scene_obs, robot_obs, sizes {camera: (H, W)}) -> {camera: (K, 3)}``."""

    def __init__(self, root: Path, cameras: tuple[str, ...]) -> None:
        path = Path(root) / LAYOUT_FILE
        try:
            data = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise DataError(f"{path}: cannot be read as JSON ({e})") from e
        if not isinstance(data, dict) or data.get("format") != LAYOUT_FORMAT or not data.get("objects"):
            raise DataError(f"{path}: not a {LAYOUT_FORMAT} file with object names")
        self.objects = tuple(data["objects"])
        self._arrays = {}
        for cam in cameras:
            file = Path(root) / LABEL_FILE.format(camera=cam)
            try:
                arr = np.load(file, mmap_mode="r", allow_pickle=False)
            except (OSError, ValueError) as e:
                raise DataError(f"{file}: the recording's object labels cannot be read ({e})") from e
            if arr.ndim != 3 or arr.shape[1:] != (len(self.objects), 3):
                raise DataError(f"{file}: shape {arr.shape}, expected (frames, {len(self.objects)}, 3)")
            self._arrays[cam] = arr

    def labels(self, frame_id: int, scene_obs: np.ndarray, robot_obs: np.ndarray,
               sizes: dict[str, tuple[int, int]]) -> dict[str, np.ndarray]:
        out = {}
        for cam in sizes:
            arr = self._arrays[cam]
            if frame_id >= len(arr):
                raise DataError(f"frame {frame_id} has no row in {LABEL_FILE.format(camera=cam)} ({len(arr)} rows)")
            out[cam] = np.array(arr[frame_id], dtype=np.float32)
        return out


class CalvinStaticLabeller:
    """What an official CALVIN frame allows: the blocks (``scene_obs`` 6:9, 12:15, 18:21, as CALVIN orders
    them: red, blue, pink) and the gripper's TCP (``robot_obs`` 0:3) in the static camera; every other label
    unknown (-1)."""

    def __init__(self) -> None:
        self.objects = OBJECTS
        self._blocks = [OBJECTS.index(b) for b in BLOCKS]
        self._gripper = OBJECTS.index(GRIPPER)

    def labels(self, frame_id: int, scene_obs: np.ndarray, robot_obs: np.ndarray,
               sizes: dict[str, tuple[int, int]]) -> dict[str, np.ndarray]:
        s = np.asarray(scene_obs, np.float64)
        out = {}
        for cam, size in sizes.items():
            lab = np.zeros((len(self.objects), 3), np.float32)
            lab[:, 2] = UNKNOWN
            if cam == "rgb_static":
                for i, k in enumerate(self._blocks):
                    lab[k] = project(s[6 + 6 * i: 9 + 6 * i], CALVIN_STATIC_VIEW, CALVIN_STATIC_PROJECTION, size)
                tcp = np.asarray(robot_obs, np.float64)[:3]
                lab[self._gripper] = project(tcp, CALVIN_STATIC_VIEW, CALVIN_STATIC_PROJECTION, size)
            out[cam] = lab
        return out
