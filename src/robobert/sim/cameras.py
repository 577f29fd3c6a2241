"""The two cameras of the play table, rendered with PyBullet's CPU TinyRenderer.

``rgb_static``: fixed, in front of the table looking back at the robot (default 200x200).
``rgb_gripper``: rides on the hand, looking along the fingers (default 84x84, fov 75 deg).
Images are ``(H, W, 3) uint8``; depth maps ``(H, W) float32`` in metres.

A third, render-only camera (:meth:`Cameras.view`) shows the table as a person standing across from
the robot, a little to its right, would see it (for rollout videos, default 480x360). It is never part
of an observation, so rendering it changes neither what a policy sees nor what demonstrations record.
"""

from __future__ import annotations

import numpy as np

STATIC_EYE = (0.0, 0.98, 1.05)
STATIC_TARGET = (0.0, 0.38, 0.0)
STATIC_FOV = 58.0
GRIPPER_FOV = 75.0
NEAR, FAR = 0.02, 3.0
VIEW_EYE = (0.70, 1.50, 1.22)
VIEW_TARGET = (0.0, 0.36, 0.12)
VIEW_FOV = 46.0
VIEW_SIZE = (360, 480)  # (height, width) of the render-only view


def _render(p, client: int, width: int, height: int, view, proj, depth: bool):
    out = p.getCameraImage(width, height, view, proj, renderer=p.ER_TINY_RENDERER, shadow=0,
                           flags=p.ER_NO_SEGMENTATION_MASK, physicsClientId=client)
    rgb = np.asarray(out[2], dtype=np.uint8).reshape(height, width, 4)[..., :3].copy()
    if not depth:
        return rgb, None
    buf = np.asarray(out[3], dtype=np.float32).reshape(height, width)
    return rgb, (FAR * NEAR / (FAR - (FAR - NEAR) * buf)).astype(np.float32)


class Cameras:
    """Renders both cameras; sizes are (height, width)."""

    def __init__(self, p, client: int, static_size: tuple[int, int], gripper_size: tuple[int, int]):
        self.p, self.client = p, client
        self.static_size, self.gripper_size = static_size, gripper_size
        h, w = static_size
        self._static_view = p.computeViewMatrix(STATIC_EYE, STATIC_TARGET, (0, 0, 1))
        self._static_proj = p.computeProjectionMatrixFOV(STATIC_FOV, w / h, NEAR, FAR)
        gh, gw = gripper_size
        self._gripper_proj = p.computeProjectionMatrixFOV(GRIPPER_FOV, gw / gh, 0.01, 2.0)

    def view(self, size: tuple[int, int] = VIEW_SIZE) -> np.ndarray:
        """The render-only view ``(H, W, 3) uint8`` of the whole table (``size`` = (H, W)); see the module
        docstring."""
        h, w = size
        key = (h, w)
        if getattr(self, "_view_key", None) != key:
            self._view_matrices = (self.p.computeViewMatrix(VIEW_EYE, VIEW_TARGET, (0, 0, 1)),
                                   self.p.computeProjectionMatrixFOV(VIEW_FOV, w / h, NEAR, FAR + 1.0))
            self._view_key = key
        return _render(self.p, self.client, w, h, *self._view_matrices, False)[0]

    def static(self, depth: bool = False):
        h, w = self.static_size
        return _render(self.p, self.client, w, h, self._static_view, self._static_proj, depth)

    def gripper_view(self, hand_pos: np.ndarray, hand_rot: np.ndarray):
        """The wrist camera's view matrix for a hand pose: position (3,), rotation matrix (3, 3) (z along
        the fingers, y the opening direction); the camera sits 5 cm along the hand's x axis."""
        forward, up = hand_rot[:, 2], hand_rot[:, 0]
        eye = hand_pos + 0.05 * up + 0.02 * forward
        return self.p.computeViewMatrix(eye.tolist(), (eye + forward).tolist(), up.tolist())

    def gripper(self, hand_pos: np.ndarray, hand_rot: np.ndarray, depth: bool = False):
        """Wrist view from the hand pose (see :meth:`gripper_view`)."""
        h, w = self.gripper_size
        return _render(self.p, self.client, w, h, self.gripper_view(hand_pos, hand_rot), self._gripper_proj, depth)
