"""Object labels of a recording: per frame and camera, where each named object is in the image.

Stored as one array per camera, ``labels_<camera>`` ``(N, K, 3) float32``, rows ``(x, y, state)`` for the
objects listed in the store manifest's ``objects`` (:data:`robobert.sim.objects.OBJECTS`): continuous pixel
coordinates at the stored image resolution (``(0, 0)`` the top-left corner, see :mod:`robobert.sim.cameras`)
and ``state`` 1 (in view), 0 (known, outside the image or behind the camera) or -1 (unknown: x = y = 0).

Play-table recordings carry ``object_layout.json`` (each unit's fixture layout); with it every label of
both cameras follows from the frame's ``scene_obs`` and ``robot_obs``. A CALVIN folder without that file
(the official datasets) gets what its frames allow (:class:`CalvinStaticLabeller`): the three blocks in the
static camera, from their positions in ``scene_obs`` and the static camera's fixed matrices (CALVIN's
camera configuration); the fixtures' places are constants of the official scene files, not of the
dataset, and the wrist camera's pose needs the official robot's camera link, so those labels are
unknown. A store without labels trains as before.
"""

from __future__ import annotations

import bisect
import json
from pathlib import Path

import numpy as np

from robobert.data.sources import DataError

LABEL_PREFIX = "labels_"
IN_VIEW, OUT_OF_VIEW, UNKNOWN = 1.0, 0.0, -1.0


def label_key(camera: str) -> str:
    """The store key of a camera's labels: ``labels_<camera>``."""
    return LABEL_PREFIX + camera


def mirror_labels(labels: np.ndarray, width: int) -> np.ndarray:
    """Labels ``(..., K, 3)`` of an image ``width`` pixels wide, for its left-right mirror image
    (:func:`robobert.data.mirror.mirror_images`): ``x -> width - x`` where the label is known."""
    out = np.array(labels, dtype=np.float32, copy=True)
    known = out[..., 2] != UNKNOWN
    out[..., 0] = np.where(known, width - out[..., 0], out[..., 0])
    return out


# CALVIN's static camera (calvin_env's camera configuration): PyBullet view / projection from these values.
CALVIN_STATIC_EYE = (2.871459009488717, -2.166602199425597, 2.555159848480571)
CALVIN_STATIC_TARGET = (-0.026242351159453392, -0.0302329882979393, 0.3920000493526459)
CALVIN_STATIC_UP = (0.4041403970338857, 0.22629790978217404, 0.8862616969685161)
CALVIN_STATIC_FOV, CALVIN_STATIC_NEAR, CALVIN_STATIC_FAR = 10.0, 0.01, 10.0


class CalvinStaticLabeller:
    """What an official CALVIN frame allows: the blocks (``scene_obs`` 6:9, 12:15, 18:21, as CALVIN orders
    them: red, blue, pink) in the static camera; every other label unknown (-1)."""

    def labels(self, frame_id: int, scene_obs: np.ndarray, robot_obs: np.ndarray,
               sizes: dict[str, tuple[int, int]]) -> dict[str, np.ndarray]:
        import pybullet

        from robobert.sim.cameras import project
        from robobert.sim.objects import OBJECTS
        from robobert.sim.scenes import BLOCKS

        out = {}
        for cam, (h, w) in sizes.items():
            lab = np.zeros((len(OBJECTS), 3), np.float32)
            lab[:, 2] = UNKNOWN
            if cam == "rgb_static":
                view = pybullet.computeViewMatrix(CALVIN_STATIC_EYE, CALVIN_STATIC_TARGET, CALVIN_STATIC_UP)
                proj = pybullet.computeProjectionMatrixFOV(CALVIN_STATIC_FOV, w / h, CALVIN_STATIC_NEAR,
                                                           CALVIN_STATIC_FAR)
                s = np.asarray(scene_obs, np.float64)
                for i, block in enumerate(BLOCKS):
                    lab[OBJECTS.index(block)] = project(s[6 + 6 * i: 9 + 6 * i], view, proj, (h, w))
            out[cam] = lab
        return out


class LayoutLabeller:
    """Labels of a play-table recording from its ``object_layout.json``.

    ``labels(frame_id, scene_obs (24,), robot_obs (15,), sizes {camera: (H, W)}) -> {camera: (K, 3)}``."""

    def __init__(self, path: Path) -> None:
        from robobert.sim.calvin_format import LAYOUT_FORMAT
        from robobert.sim.scenes import get_scene, with_layout

        try:
            data = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise DataError(f"{path}: cannot be read as JSON ({e})") from e
        if not isinstance(data, dict) or data.get("format") != LAYOUT_FORMAT or not isinstance(data.get("units"), list):
            raise DataError(f"{path}: not a {LAYOUT_FORMAT} file")
        self.path = Path(path)
        self._starts, self._units = [], []
        try:
            for u in sorted(data["units"], key=lambda u: u["frames"][0]):
                spec = None if u.get("layout") is None else with_layout(get_scene(u["scene"]), u["layout"])
                self._starts.append(int(u["frames"][0]))
                self._units.append((int(u["frames"][1]), spec))
        except (KeyError, TypeError, ValueError, IndexError) as e:
            raise DataError(f"{path}: malformed unit record ({type(e).__name__}: {e})") from e

    def spec_of(self, frame_id: int):
        """The fixture layout (SceneSpec) of the unit holding ``frame_id``, or None when it is not known."""
        i = bisect.bisect_right(self._starts, frame_id) - 1
        if i < 0 or frame_id > self._units[i][0]:
            return None
        return self._units[i][1]

    def labels(self, frame_id: int, scene_obs: np.ndarray, robot_obs: np.ndarray,
               sizes: dict[str, tuple[int, int]]) -> dict[str, np.ndarray]:
        from robobert.sim.objects import OBJECTS, frame_labels

        spec = self.spec_of(frame_id)
        if spec is None:
            unknown = np.zeros((len(OBJECTS), 3), np.float32)
            unknown[:, 2] = UNKNOWN
            return {cam: unknown.copy() for cam in sizes}
        return frame_labels(spec, scene_obs, robot_obs, sizes)
