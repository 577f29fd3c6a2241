"""Object labels: where each named object of the play table is, in the world and in every camera image.

The named objects (``OBJECTS``) are the three blocks (their centres), the button (top of its cap), the
switch (its knob), the drawer's handle bar, the sliding door's knob, the LED and the lightbulb. Their
world points follow from a frame's ``scene_obs`` (block poses, joint values of the door, drawer, button
and switch) and the episode's fixture layout (a :class:`~robobert.sim.scenes.SceneSpec`, which
``--fixture-jitter`` / ``--fixture-swap`` change per unit). Projected with the cameras' matrices
(:mod:`robobert.sim.cameras`; the wrist camera's pose follows from ``robot_obs``' TCP pose) they give,
per camera, ``(K, 3)`` float32 rows ``(x, y, in_view)`` at the image's own resolution.

``in_view`` is 1 when the point lies inside the image in front of the camera; occlusion (by the arm or
another object) is not tested. The mapping from a task to the object its instruction names is
:data:`TASK_OBJECT` (tasks that name no single object, ``place_in_*``, ``stack_block``,
``unstack_block``, map to none).
"""

from __future__ import annotations

import numpy as np

from robobert.sim import assets
from robobert.sim.cameras import (gripper_projection, gripper_view_from_tcp, project, static_projection,
                                  static_view)
from robobert.sim.scenes import BLOCKS, SHELF_DEPTH, SHELF_LENGTH, SHELF_TOP, SLIDER_Y, SWITCH_RANGE, SceneSpec

OBJECTS = ("red_block", "blue_block", "pink_block", "button", "switch", "drawer_handle", "slider_handle", "led",
           "lightbulb")
LABEL_CAMERAS = ("rgb_static", "rgb_gripper")


_FIXTURE_TASKS = {"move_slider_left": "slider_handle", "move_slider_right": "slider_handle",
                  "open_drawer": "drawer_handle", "close_drawer": "drawer_handle",
                  "turn_on_led": "button", "turn_off_led": "button",
                  "turn_on_lightbulb": "switch", "turn_off_lightbulb": "switch"}


def _task_object(task: str) -> str | None:
    blocks = [b for b in BLOCKS if f"_{b}_" in f"_{task}_"]
    return blocks[0] if len(blocks) == 1 else _FIXTURE_TASKS.get(task)


def task_object(task: str) -> int:
    """Index into ``OBJECTS`` of the object a task's instruction names (what the hand must reach), or -1:
    a block task names its block, the LED tasks the button, the lightbulb tasks the switch, the drawer
    and slider tasks their handles."""
    name = _task_object(task)
    return -1 if name is None else OBJECTS.index(name)


def object_points(spec: SceneSpec, scene_obs: np.ndarray) -> np.ndarray:
    """World points ``(..., K, 3)`` of ``OBJECTS`` for ``scene_obs`` ``(..., 24)`` in the layout ``spec``."""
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


def frame_labels(spec: SceneSpec, scene_obs: np.ndarray, robot_obs: np.ndarray,
                 sizes: dict[str, tuple[int, int]]) -> dict[str, np.ndarray]:
    """Labels of one frame: ``{camera: (K, 3) float32 (x, y, in_view)}`` for the cameras of ``sizes``
    (``{"rgb_static": (H, W), "rgb_gripper": (h, w)}``), from ``scene_obs`` (24,) and ``robot_obs`` (15,)."""
    pts = object_points(spec, scene_obs)
    out = {}
    for cam, size in sizes.items():
        if cam == "rgb_static":
            view, proj = static_view(), static_projection(size)
        elif cam == "rgb_gripper":
            ro = np.asarray(robot_obs, np.float64)
            view, proj = gripper_view_from_tcp(ro[:3], ro[3:6]), gripper_projection(size)
        else:
            raise ValueError(f"no camera model for {cam!r}; the play table has {LABEL_CAMERAS}")
        out[cam] = project(pts, view, proj, size)
    return out
