"""The two cameras of the play table: their view and projection matrices, rendering, and projection.

``rgb_static``: fixed, in front of the table looking back at the robot (default 200x200).
``rgb_gripper``: rides on the hand, looking along the fingers (default 84x84, fov 75 deg).
Images are ``(H, W, 3) uint8``; depth maps ``(H, W) float32`` in metres.

The matrices are PyBullet's (OpenGL conventions, 16 floats in column-major order); this module is their
one home: rendering (:class:`Cameras`) and the object labels of :mod:`robobert.sim.objects` (projected by
:func:`robobert.data.labels.project`) take them from the same functions.

Pixel coordinates are continuous: ``(0, 0)`` is the top-left corner of the image, pixel column ``i``
covers ``[i, i + 1)``, so a point at ``x`` lies in column ``floor(x)`` and the image spans ``[0, W]``.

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
GRIPPER_NEAR, GRIPPER_FAR = 0.01, 2.0
HAND_TO_TCP = 0.105  # metres from the hand link to the TCP (panda_grasptarget) along the hand's z axis
CAMERA_UP_OFFSET = 0.05  # the wrist camera sits this far along the hand's x axis ...
CAMERA_FORWARD_OFFSET = 0.02  # ... and this far along its z axis (the fingers' direction)
VIEW_EYE = (0.70, 1.50, 1.22)
VIEW_TARGET = (0.0, 0.36, 0.12)
VIEW_FOV = 46.0
VIEW_SIZE = (360, 480)  # (height, width) of the render-only view


def _pybullet():
    import pybullet

    return pybullet


def static_view() -> tuple[float, ...]:
    """The static camera's view matrix (16 floats, column-major)."""
    return tuple(_pybullet().computeViewMatrix(STATIC_EYE, STATIC_TARGET, (0, 0, 1)))


def static_projection(size: tuple[int, int]) -> tuple[float, ...]:
    """The static camera's projection matrix for images of ``size`` (height, width)."""
    h, w = size
    return tuple(_pybullet().computeProjectionMatrixFOV(STATIC_FOV, w / h, NEAR, FAR))


def gripper_projection(size: tuple[int, int]) -> tuple[float, ...]:
    """The wrist camera's projection matrix for images of ``size`` (height, width)."""
    h, w = size
    return tuple(_pybullet().computeProjectionMatrixFOV(GRIPPER_FOV, w / h, GRIPPER_NEAR, GRIPPER_FAR))


def gripper_view(hand_pos: np.ndarray, hand_rot: np.ndarray) -> tuple[float, ...]:
    """The wrist camera's view matrix for a hand pose: position (3,), rotation matrix (3, 3) (z along the
    fingers, y the opening direction); the camera sits 5 cm along the hand's x axis, 2 cm along its z."""
    hand_pos, hand_rot = np.asarray(hand_pos, np.float64), np.asarray(hand_rot, np.float64)
    forward, up = hand_rot[:, 2], hand_rot[:, 0]
    eye = hand_pos + CAMERA_UP_OFFSET * up + CAMERA_FORWARD_OFFSET * forward
    return tuple(_pybullet().computeViewMatrix(eye.tolist(), (eye + forward).tolist(), up.tolist()))


def euler_to_matrix(euler: np.ndarray) -> np.ndarray:
    """PyBullet's XYZ Euler angles ``(..., 3)`` -> rotation matrices ``(..., 3, 3)`` (``Rz @ Ry @ Rx``)."""
    e = np.asarray(euler, np.float64)
    cx, cy, cz = np.cos(e[..., 0]), np.cos(e[..., 1]), np.cos(e[..., 2])
    sx, sy, sz = np.sin(e[..., 0]), np.sin(e[..., 1]), np.sin(e[..., 2])
    rows = [[cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx],
            [sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx],
            [-sy, cy * sx, cy * cx]]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def gripper_view_from_tcp(tcp_pos: np.ndarray, tcp_euler: np.ndarray) -> tuple[float, ...]:
    """The wrist camera's view matrix from the TCP pose that ``robot_obs`` records (xyz, XYZ Euler): the hand
    link has the TCP's orientation and sits ``HAND_TO_TCP`` behind it along the fingers."""
    rot = euler_to_matrix(tcp_euler)
    return gripper_view(np.asarray(tcp_pos, np.float64) - HAND_TO_TCP * rot[:, 2], rot)


def _render(p, client: int, width: int, height: int, view, proj, depth: bool, near: float, far: float,
            mask: bool = False):
    out = p.getCameraImage(width, height, view, proj, renderer=p.ER_TINY_RENDERER, shadow=0,
                           flags=0 if mask else p.ER_NO_SEGMENTATION_MASK, physicsClientId=client)
    rgb = np.asarray(out[2], dtype=np.uint8).reshape(height, width, 4)[..., :3].copy()
    if mask:  # the body id seen at each pixel (-1: none)
        return rgb, np.asarray(out[4], dtype=np.int32).reshape(height, width)
    if not depth:
        return rgb, None
    buf = np.asarray(out[3], dtype=np.float32).reshape(height, width)
    return rgb, (far * near / (far - (far - near) * buf)).astype(np.float32)


class Cameras:
    """Renders both cameras; sizes are (height, width)."""

    def __init__(self, p, client: int, static_size: tuple[int, int], gripper_size: tuple[int, int]):
        self.p, self.client = p, client
        self.static_size, self.gripper_size = static_size, gripper_size
        self._static_view = static_view()
        self._static_proj = static_projection(static_size)
        self._gripper_proj = gripper_projection(gripper_size)

    def view(self, size: tuple[int, int] = VIEW_SIZE) -> np.ndarray:
        """The render-only view ``(H, W, 3) uint8`` of the whole table (``size`` = (H, W)); see the module
        docstring."""
        h, w = size
        key = (h, w)
        if getattr(self, "_view_key", None) != key:
            self._view_matrices = (self.p.computeViewMatrix(VIEW_EYE, VIEW_TARGET, (0, 0, 1)),
                                   self.p.computeProjectionMatrixFOV(VIEW_FOV, w / h, NEAR, FAR + 1.0))
            self._view_key = key
        return _render(self.p, self.client, w, h, *self._view_matrices, False, NEAR, FAR + 1.0)[0]

    def static(self, depth: bool = False):
        h, w = self.static_size
        return _render(self.p, self.client, w, h, self._static_view, self._static_proj, depth, NEAR, FAR)

    def gripper_view(self, hand_pos: np.ndarray, hand_rot: np.ndarray):
        """The wrist camera's view matrix for a hand pose (see :func:`gripper_view`)."""
        return gripper_view(hand_pos, hand_rot)

    def with_masks(self, hand_pos: np.ndarray, hand_rot: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Both cameras with the body id seen at each pixel: ``{camera: (rgb (H, W, 3) uint8, ids (H, W) int32)}``
        (the same pixels as :meth:`static` / :meth:`gripper`; -1 where no body is)."""
        (h, w), (gh, gw) = self.static_size, self.gripper_size
        return {"rgb_static": _render(self.p, self.client, w, h, self._static_view, self._static_proj, False, NEAR,
                                      FAR, mask=True),
                "rgb_gripper": _render(self.p, self.client, gw, gh, gripper_view(hand_pos, hand_rot), self._gripper_proj,
                                       False, GRIPPER_NEAR, GRIPPER_FAR, mask=True)}

    def gripper(self, hand_pos: np.ndarray, hand_rot: np.ndarray, depth: bool = False):
        """Wrist view from the hand pose (see :func:`gripper_view`)."""
        h, w = self.gripper_size
        return _render(self.p, self.client, w, h, gripper_view(hand_pos, hand_rot), self._gripper_proj, depth,
                       GRIPPER_NEAR, GRIPPER_FAR)
