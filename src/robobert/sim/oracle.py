"""``TaskOracle``: which tasks were completed between two ``env.get_info()`` snapshots (CALVIN's semantics).

Thresholds (start vs now), as CALVIN's task checker defines them:
- rotate: relative rotation about z beyond +60 deg (left, counter-clockwise seen from above) or -60 deg
  (right), tilt about x and y under 30 deg, centre moved less than 0.1 m, the block touching something
  other than the robot at the end;
- push: x moved more than +0.1 m (right) / -0.1 m (left), resting on the same surface at start and end;
- slider: moved more than 0.15 (left = positive joint); drawer: more than 0.12 (open = positive);
- lift from a surface: resting on that surface at the start, risen more than 0.05 m, touched only by the robot;
- place: the robot held exactly one block at the start, no longer touches it, and it rests on the shelf
  plank (``place_in_slider``) or the drawer tray (``place_in_drawer``);
- stack: a block not touching any block at the start rests on a block at the end, robot not touching it;
  unstack: a block resting on a block at the start touches no block and not the robot at the end;
- led / lightbulb: the logical state flips in the named direction.
"""

from __future__ import annotations

import numpy as np

from robobert.sim.scenes import BLOCKS
from robobert.sim.tasks import TASKS, check_task

ROTATE_DEG = 60.0
TILT_DEG = 30.0
ROTATE_MAX_TRAVEL = 0.1
PUSH_DX = 0.1
SLIDER_DELTA = 0.15
DRAWER_DELTA = 0.12
LIFT_DZ = 0.05


def _quat_to_matrix(q) -> np.ndarray:
    x, y, z, w = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def relative_euler_deg(q_start, q_end) -> np.ndarray:
    """XYZ (extrinsic) Euler angles, degrees, of the rotation taking orientation q_start to q_end (xyzw)."""
    r = _quat_to_matrix(q_end) @ _quat_to_matrix(q_start).T
    # r = Rz(c) Ry(b) Rx(a)
    b = np.arcsin(np.clip(-r[2, 0], -1.0, 1.0))
    a = np.arctan2(r[2, 1], r[2, 2])
    c = np.arctan2(r[1, 0], r[0, 0])
    return np.degrees([a, b, c])


def _on_block(block_info: dict) -> bool:
    return block_info["support"] in BLOCKS


def _touches_block(block_info: dict) -> bool:
    return any(c in BLOCKS for c in block_info["contacts"])


class TaskOracle:
    """``completed(start_info, info) -> set of task names`` (restricted to ``tasks``, default all supported)."""

    def __init__(self, tasks: list[str] | tuple[str, ...] | None = None):
        self.tasks = tuple(check_task(t) for t in (tasks if tasks is not None else TASKS))

    def completed(self, start_info: dict, info: dict) -> set[str]:
        return {t for t in self.tasks if self.check(t, start_info, info)}

    def check(self, task: str, start: dict, end: dict) -> bool:
        """Whether ``task`` is completed between the ``start`` and ``end`` info dicts."""
        parts = task.split("_")
        if task.startswith("rotate_"):
            return self._rotate(f"{parts[1]}_block", 1 if parts[3] == "left" else -1, start, end)
        if task.startswith("push_"):
            return self._push(f"{parts[1]}_block", 1 if parts[3] == "right" else -1, start, end)
        if task.startswith("lift_"):
            return self._lift(f"{parts[1]}_block", parts[3], start, end)
        if task.startswith("move_slider_"):
            delta = end["scene"]["slider"] - start["scene"]["slider"]
            return delta > SLIDER_DELTA if task.endswith("left") else delta < -SLIDER_DELTA
        if task in ("open_drawer", "close_drawer"):
            delta = end["scene"]["drawer"] - start["scene"]["drawer"]
            return delta > DRAWER_DELTA if task == "open_drawer" else delta < -DRAWER_DELTA
        if task.startswith("place_in_"):
            return self._place("slider" if task == "place_in_slider" else "drawer", start, end)
        if task == "stack_block":
            return any(not _touches_block(start["blocks"][b]) and _on_block(end["blocks"][b])
                       and "robot" not in end["blocks"][b]["contacts"] for b in BLOCKS)
        if task == "unstack_block":
            return any(_on_block(start["blocks"][b]) and not _touches_block(end["blocks"][b])
                       and "robot" not in end["blocks"][b]["contacts"] for b in BLOCKS)
        if task.startswith("turn_"):
            light = "led" if task.endswith("_led") else "lightbulb"
            want = 1 if parts[1] == "on" else 0
            return start["scene"][light] == 1 - want and end["scene"][light] == want
        raise AssertionError(task)

    @staticmethod
    def _rotate(block: str, sign: int, start: dict, end: dict) -> bool:
        s, e = start["blocks"][block], end["blocks"][block]
        if np.linalg.norm(np.subtract(e["pos"], s["pos"])) > ROTATE_MAX_TRAVEL:
            return False
        if not set(e["contacts"]) - {"robot"}:
            return False
        ax, ay, az = relative_euler_deg(s["orn"], e["orn"])
        if abs(ax) > TILT_DEG or abs(ay) > TILT_DEG:
            return False
        return az > ROTATE_DEG if sign > 0 else az < -ROTATE_DEG

    @staticmethod
    def _push(block: str, sign: int, start: dict, end: dict) -> bool:
        s, e = start["blocks"][block], end["blocks"][block]
        if s["support"] is None or s["support"] != e["support"] or s["support"] in BLOCKS:
            return False
        dx = e["pos"][0] - s["pos"][0]
        return dx > PUSH_DX if sign > 0 else dx < -PUSH_DX

    @staticmethod
    def _lift(block: str, surface: str, start: dict, end: dict) -> bool:
        s, e = start["blocks"][block], end["blocks"][block]
        if s["support"] != surface:
            return False
        return e["pos"][2] - s["pos"][2] > LIFT_DZ and e["contacts"] == ["robot"]

    @staticmethod
    def _place(surface: str, start: dict, end: dict) -> bool:
        held = [b for b in BLOCKS if "robot" in start["blocks"][b]["contacts"]]
        if len(held) != 1:
            return False
        e = end["blocks"][held[0]]
        return "robot" not in e["contacts"] and e["support"] == surface
