"""Object labels: where each named object of the play table is, in the world and in every camera image.

The named objects (``OBJECTS``) are the three blocks (their centres), the button (top of its cap), the
switch (its knob), the drawer's handle bar, the sliding door's knob, the LED and the lightbulb
(``SCENE_OBJECTS``), and last the gripper itself (its TCP, between the fingertips). The scene objects' world
points follow from a frame's ``scene_obs`` (block poses, joint values of the door, drawer, button and
switch) and the episode's fixture layout (a :class:`~robobert.sim.scenes.SceneSpec`, which
``--fixture-jitter`` / ``--fixture-swap`` change per unit); the gripper's from ``robot_obs``' TCP position.
Projected with the cameras' matrices (:mod:`robobert.sim.cameras`; the wrist camera's pose follows from
``robot_obs``' TCP pose) they give, per camera, ``(K, 3)`` float32 rows ``(x, y, in_view)`` at the image's
own resolution.

``in_view`` is 1 when the point lies inside the image in front of the camera; occlusion (by the arm or
another object) is not tested. The names and the object each task's instruction names
(``OBJECTS``, ``task_object``) are part of the task model (:mod:`robobert.task_model`).
"""

from __future__ import annotations

import numpy as np

from robobert.sim import assets
from robobert.data.labels import project
from robobert.sim.cameras import gripper_projection, gripper_view_from_tcp, static_projection, static_view
from robobert.sim.scenes import BLOCKS, SHELF_DEPTH, SHELF_LENGTH, SHELF_TOP, SLIDER_Y, SWITCH_RANGE, SceneSpec

LABEL_CAMERAS = ("rgb_static", "rgb_gripper")


def object_points(spec: SceneSpec, scene_obs: np.ndarray) -> np.ndarray:
    """World points ``(..., K, 3)`` of ``SCENE_OBJECTS`` for ``scene_obs`` ``(..., 24)`` in the layout ``spec``."""
    s = np.asarray(scene_obs, np.float64)
    slider, drawer, button, switch = s[..., 0], s[..., 1], s[..., 2], s[..., 3]

    def at(x, y, z):
        return np.stack(np.broadcast_arrays(x, y, z), axis=-1)

    blocks = [s[..., 6 + 6 * i: 9 + 6 * i] for i in range(len(BLOCKS))]
    bx, by = spec.button_xy
    sx, sy = spec.switch_xy
    dx, dy = spec.drawer_xy
    cap_top = assets.BUTTON_BASE[2] + assets.BUTTON_CAP[2]
    points = [
        *blocks,
        at(bx, by, cap_top + button),
        at(sx - SWITCH_RANGE / 2 + switch, sy, assets.SWITCH_RAIL[2] + assets.SWITCH_KNOB[2] / 2),
        at(dx, dy - drawer - assets.TRAY_HALF - assets.HANDLE_GAP, 0.002 + assets.HANDLE_Z),
        at(spec.slider_x + SHELF_LENGTH / 4 - slider, SLIDER_Y - SHELF_DEPTH / 2 + assets.DOOR_THICK / 2,
           SHELF_TOP + 0.001 + assets.DOOR_HEIGHT + assets.KNOB_SIZE[2] / 2),
        at(*spec.led_xy, 0.005),
        at(*spec.lightbulb_xy, assets.BULB_HEIGHT),
    ]
    return np.stack([np.broadcast_to(p, np.broadcast_shapes(*(q.shape for q in points))) for p in points], axis=-2)


def recording_labels(spec: SceneSpec, scene_obs: np.ndarray, robot_obs: np.ndarray,
                     sizes: dict[str, tuple[int, int]]) -> dict[str, np.ndarray]:
    """Labels of N frames in one layout: ``{camera: (N, K, 3) float32 (x, y, in_view)}`` (``OBJECTS``: the
    scene's objects, then the gripper's TCP) for the cameras of
    ``sizes`` (``{"rgb_static": (H, W), "rgb_gripper": (h, w)}``), from ``scene_obs`` (N, 24) and
    ``robot_obs`` (N, 15) (the wrist camera's pose from its TCP pose)."""
    ro = np.atleast_2d(np.asarray(robot_obs, np.float64))
    pts = np.concatenate([object_points(spec, np.atleast_2d(scene_obs)), ro[:, None, :3]], axis=1)  # + gripper
    out = {}
    for cam, size in sizes.items():
        if cam == "rgb_static":
            out[cam] = project(pts, static_view(), static_projection(size), size)
        elif cam == "rgb_gripper":
            proj = gripper_projection(size)
            out[cam] = np.stack([project(p, gripper_view_from_tcp(r[:3], r[3:6]), proj, size) for p, r in zip(pts, ro)])
        else:
            raise ValueError(f"no camera model for {cam!r}; the play table has {LABEL_CAMERAS}")
    return out


def frame_labels(spec: SceneSpec, scene_obs: np.ndarray, robot_obs: np.ndarray,
                 sizes: dict[str, tuple[int, int]]) -> dict[str, np.ndarray]:
    """Labels of one frame: ``{camera: (K, 3)}`` (see :func:`recording_labels`)."""
    return {cam: lab[0] for cam, lab in recording_labels(spec, scene_obs, robot_obs, sizes).items()}
