"""Scripted experts: waypoint scripts over the privileged physics state that solve each task.

    expert = ScriptedExpert(env, noise=0.0, seed=0)
    expert.start("open_drawer")        # plans from the current physics state; TaskNotFeasible if it cannot
    # (or ScriptedExpert(env, "open_drawer"), which starts the task at once)
    while not expert.done:
        obs, _, _, info = env.step(expert.act())

``act()`` returns CALVIN-style 7-d relative actions (xyz and Euler in [-1, 1], gripper +-1), exactly what
``env.step`` executes, so a recording of them is a faithful demonstration. The expert moves the
*target* pose the environment stores towards each waypoint (at most ``speed`` x 2 cm per step), holds
it until the arm has caught up, and then goes on. Grasping is physical: fingers close on the block and
friction holds it. ``noise`` adds Gaussian noise (std in action units) to the translation part of each
action; the next actions correct it, since the expert always aims from the current target.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import numpy as np

from robobert.sim.assets import BUTTON_CAP, DOOR_HEIGHT, HANDLE_GAP, HANDLE_Z, KNOB_SIZE, SWITCH_KNOB, TRAY_HALF
from robobert.sim.env import ORN_SCALE, POS_SCALE
from robobert.sim.robot import DOWN_EULER
from robobert.sim.scenes import (BLOCKS, BUTTON_TRAVEL, DRAWER_RANGE, SHELF_LENGTH, SHELF_TOP, SLIDER_RANGE,
                                 SLIDER_Y, SWITCH_RANGE)
from robobert.sim.oracle import TaskOracle
from robobert.sim.symbolic import place_position, task_state
from robobert.sim.tasks import check_task
from robobert.task_model import PLAYTABLE

if TYPE_CHECKING:
    from robobert.sim.env import PlayTableEnv

NOMINAL_YAW = float(DOWN_EULER[2])  # fingers open along x
OPEN, CLOSE = 1.0, -1.0
TRANSIT_Z = 0.20
SHELF_TRANSIT_Z = 0.27
ROTATE_TURN = np.radians(78.0)  # the oracle wants more than 60 deg
FINGER_HALF = 0.03  # half extent of the closed fingers along their closing axis (x at the nominal yaw)


class TaskNotFeasible(RuntimeError):
    """The expert cannot attempt this task from the current state (its precondition does not hold)."""


def drawer_hook(tray_xy) -> tuple[float, float]:
    """Table position (x, y) where the closed fingers hook a drawer whose tray is centred at ``tray_xy``:
    in the gap between the tray's front face and its handle bar."""
    return float(tray_xy[0]), float(tray_xy[1] - TRAY_HALF - (HANDLE_GAP - 0.006) / 2)


@dataclasses.dataclass
class Waypoint:
    """Target TCP position (3,), yaw (rad), gripper command; ``hold`` extra steps once reached."""

    pos: np.ndarray
    yaw: float
    gripper: float
    hold: int = 0
    speed: float = 1.0
    tol: float = 0.006  # how close the real TCP must be before moving on (or ``max_wait`` steps pass)
    max_wait: int = 25


def _wrap(a: float) -> float:
    return float((a + np.pi) % (2 * np.pi) - np.pi)


def grasp_yaw(block_yaw: float, turn: float = 0.0) -> float:
    """TCP yaw that puts the fingers across two faces of a cube of yaw ``block_yaw``.

    Of the four face pairs, the one is chosen that keeps the hand nearest the nominal yaw both at the
    grasp and after a following turn by ``turn`` radians (the wrist's comfortable range is about +-90 deg)."""
    phi = _wrap(block_yaw) % (np.pi / 2)  # in [0, pi/2)
    offsets = [phi + k * np.pi / 2 for k in (-2, -1, 0, 1)]
    best = min(offsets, key=lambda o: max(abs(o), abs(o + turn)))
    return NOMINAL_YAW + best


class ScriptedExpert:
    """Solves one task at a time in ``env`` (a :class:`~robobert.sim.env.PlayTableEnv`)."""

    def __init__(self, env: "PlayTableEnv", task: str | None = None, noise: float = 0.0, seed: int = 0):
        if noise < 0:
            raise ValueError(f"noise must be >= 0, got {noise}")
        self.env, self.noise = env, noise
        self.rng = np.random.default_rng(seed)
        self.task: str | None = None
        self._plan: list[Waypoint] = []
        self._i = 0
        self._held = 0
        self._waited = 0
        if task is not None:
            self.start(task)

    # -- public -------------------------------------------------------------------------------
    @property
    def done(self) -> bool:
        return self._i >= len(self._plan)

    def feasible(self, task: str) -> bool:
        """Whether the current state allows ``task`` (its precondition in the play table's task model)."""
        return PLAYTABLE.can_attempt(task_state(self.env.get_info()), task)

    def start(self, task: str) -> None:
        """Plan ``task`` from the current physics state (raises TaskNotFeasible or UnknownTaskError)."""
        check_task(task)
        if not self.feasible(task):
            raise TaskNotFeasible(f"{task} is not feasible from {self.env.get_symbolic_state()}")
        self.task = task
        self._plan = self._make_plan(task, self.env.get_info())
        self._i = self._held = self._waited = 0

    def act(self, obs: dict | None = None) -> np.ndarray:
        """The next (7,) float32 relative action (``obs`` is unused: the expert reads the physics)."""
        env = self.env
        if self.done:
            return np.array([0, 0, 0, 0, 0, 0, env.gripper_action], dtype=np.float32)
        wp = self._plan[self._i]
        delta = wp.pos - env.target_pos
        dist = np.linalg.norm(delta)
        limit = wp.speed * POS_SCALE
        if dist > limit:
            delta = delta * (limit / dist)
        rel_pos = delta / POS_SCALE
        target_euler = np.array([DOWN_EULER[0], DOWN_EULER[1], wp.yaw])
        rel_orn = np.array([_wrap(t - c) for t, c in zip(target_euler, env.target_euler)]) / ORN_SCALE
        rel_orn = np.clip(rel_orn, -1, 1)
        if self.noise > 0:
            rel_pos = rel_pos + self.rng.normal(0, self.noise, 3)
        action = np.concatenate([np.clip(rel_pos, -1, 1), rel_orn, [wp.gripper]]).astype(np.float32)
        self._advance(wp, dist, rel_orn)
        return action

    # -- waypoint bookkeeping ---------------------------------------------------------------------
    def _advance(self, wp: Waypoint, dist: float, rel_orn: np.ndarray) -> None:
        reached_target = dist <= wp.speed * POS_SCALE and np.all(np.abs(rel_orn) < 1)
        if not reached_target:
            return
        tcp, _ = self.env.arm.tcp_pose()
        self._waited += 1
        if np.linalg.norm(tcp - wp.pos) > wp.tol and self._waited < wp.max_wait:
            return
        self._held += 1
        if self._held > wp.hold:
            self._i += 1
            self._held = self._waited = 0

    # -- plans ------------------------------------------------------------------------------------
    def _make_plan(self, task: str, info: dict) -> list[Waypoint]:
        parts = task.split("_")
        if task.startswith(("rotate_", "push_", "lift_")):
            block = f"{parts[1]}_block"
            if task.startswith("rotate_"):
                return self._rotate(info, block, +1 if parts[3] == "left" else -1)
            if task.startswith("push_"):
                return self._push(info, block, +1 if parts[3] == "right" else -1)
            return self._lift(info, block)
        if task.startswith("move_slider_"):
            return self._slider(info, +1 if task.endswith("left") else -1)
        if task in ("open_drawer", "close_drawer"):
            return self._drawer(info, +1 if task == "open_drawer" else -1)
        if task.endswith("_led"):
            return self._button(info)
        if task.endswith("_lightbulb"):
            return self._switch(info, +1 if "_on_" in task else -1)
        if task.startswith("place_in_"):
            return self._place(info, parts[2])
        if task == "stack_block":
            return self._stack(info)
        if task == "unstack_block":
            return self._unstack(info)
        raise AssertionError(task)

    def _tcp(self) -> np.ndarray:
        return np.array(self.env.target_pos, dtype=np.float64)

    def _up_from_here(self, z: float, yaw: float, gripper: float) -> list[Waypoint]:
        here = self._tcp()
        return [Waypoint(np.array([here[0], here[1], max(here[2], z)]), yaw, gripper)]

    def _grasp(self, info: dict, block: str, turn: float = 0.0, transit: float = TRANSIT_Z) -> tuple[list[Waypoint], float, np.ndarray]:
        """Approach from above, descend, close: -> (waypoints, yaw, grasp position)."""
        b = info["blocks"][block]
        pos = np.array(b["pos"])
        yaw = grasp_yaw(b["euler"][2], turn)
        grasp = pos + np.array([0, 0, 0.002])
        above = np.array([pos[0], pos[1], max(transit, pos[2] + 0.10)])
        plan = self._up_from_here(transit, self.env.target_euler[2], OPEN) + [
            Waypoint(above, yaw, OPEN, tol=0.01),
            Waypoint(pos + np.array([0, 0, 0.04]), yaw, OPEN, speed=0.6),
            Waypoint(grasp, yaw, OPEN, speed=0.4, hold=2),
            Waypoint(grasp, yaw, CLOSE, hold=10),
        ]
        return plan, yaw, grasp

    def _lift(self, info: dict, block: str) -> list[Waypoint]:
        plan, yaw, grasp = self._grasp(info, block, transit=SHELF_TRANSIT_Z if info["blocks"][block]["pos"][2] > 0.06 else TRANSIT_Z)
        plan.append(Waypoint(grasp + np.array([0, 0, 0.14]), yaw, CLOSE, speed=0.5))
        return plan

    def _rotate(self, info: dict, block: str, sign: int) -> list[Waypoint]:
        plan, yaw, grasp = self._grasp(info, block, turn=sign * ROTATE_TURN)
        turned = yaw + sign * ROTATE_TURN
        up = grasp + np.array([0, 0, 0.025])
        plan += [
            Waypoint(up, yaw, CLOSE, speed=0.4),
            Waypoint(up, turned, CLOSE, hold=3),
            Waypoint(grasp + np.array([0, 0, 0.003]), turned, CLOSE, speed=0.3, hold=3),
            Waypoint(grasp + np.array([0, 0, 0.003]), turned, OPEN, hold=8),
            Waypoint(grasp + np.array([0, 0, 0.12]), turned, OPEN, speed=0.6),
        ]
        return plan

    def _push(self, info: dict, block: str, sign: int) -> list[Waypoint]:
        b = info["blocks"][block]
        pos = np.array(b["pos"])
        half = b["size"] / 2
        z = max(pos[2] - half + 0.018, 0.02)
        start = np.array([pos[0] - sign * (half + FINGER_HALF + 0.015), pos[1], z])
        end = start + np.array([sign * 0.17, 0, 0])
        yaw = grasp_yaw(b["euler"][2])  # a finger's flat outer face against the cube's face
        return self._up_from_here(TRANSIT_Z, yaw, CLOSE) + [
            Waypoint(np.array([start[0], start[1], TRANSIT_Z]), yaw, CLOSE, tol=0.01),
            Waypoint(start, yaw, CLOSE, speed=0.6),
            Waypoint(end, yaw, CLOSE, speed=0.5, hold=2),
            Waypoint(end + np.array([-sign * 0.02, 0, 0]), yaw, CLOSE, speed=0.5),
            Waypoint(end + np.array([-sign * 0.02, 0, 0.10]), yaw, CLOSE, speed=0.6),
        ]

    def _link_pos(self, uid: int) -> np.ndarray:
        env = self.env
        return np.array(env.p.getLinkState(uid, 0, computeForwardKinematics=True, physicsClientId=env.client)[4])

    def _slider(self, info: dict, sign: int) -> list[Waypoint]:
        """sign +1: move the door left (-x)."""
        q = info["scene"]["slider"]
        door = self._link_pos(self.env.handles.shelf)
        knob = door + np.array([0, 0, DOOR_HEIGHT + KNOB_SIZE[2] / 2])
        travel = (SLIDER_RANGE - q if sign > 0 else q) + 0.02
        start = knob + np.array([sign * (KNOB_SIZE[0] / 2 + FINGER_HALF + 0.012), 0, 0.004])
        end = start + np.array([-sign * travel, 0, 0])
        yaw = NOMINAL_YAW
        return self._up_from_here(SHELF_TRANSIT_Z, yaw, CLOSE) + [
            Waypoint(np.array([start[0], start[1], SHELF_TRANSIT_Z]), yaw, CLOSE, tol=0.01),
            Waypoint(start, yaw, CLOSE, speed=0.6),
            Waypoint(end, yaw, CLOSE, speed=0.5, hold=2, max_wait=10),
            Waypoint(end + np.array([0, 0, 0.10]), yaw, CLOSE, speed=0.6),
        ]

    def _drawer(self, info: dict, sign: int) -> list[Waypoint]:
        """sign +1: pull the drawer open (towards -y)."""
        q = info["scene"]["drawer"]
        start = np.array([*drawer_hook(self._link_pos(self.env.handles.drawer)), HANDLE_Z + 0.004])
        travel = (min(DRAWER_RANGE - 0.01, 0.21) - q if sign > 0 else q + 0.01)
        end = start + np.array([0, -sign * travel, 0])
        yaw = NOMINAL_YAW
        return self._up_from_here(TRANSIT_Z, yaw, CLOSE) + [
            Waypoint(np.array([start[0], start[1], 0.14]), yaw, CLOSE, tol=0.006),
            Waypoint(start, yaw, CLOSE, speed=0.5, tol=0.005),
            Waypoint(end, yaw, CLOSE, speed=0.5, hold=2, max_wait=10),
            Waypoint(end + np.array([0, 0, 0.12]), yaw, CLOSE, speed=0.6),
        ]

    def _button(self, info: dict) -> list[Waypoint]:
        cap = self._link_pos(self.env.handles.button)
        top = cap[2] + BUTTON_CAP[2]
        press = np.array([cap[0], cap[1], top - 0.006])  # below the full travel: the cap bottoms out first
        yaw = NOMINAL_YAW
        return self._up_from_here(TRANSIT_Z, yaw, CLOSE) + [
            Waypoint(np.array([cap[0], cap[1], top + 0.08]), yaw, CLOSE, tol=0.008),
            Waypoint(press, yaw, CLOSE, speed=0.4, hold=3, max_wait=10),
            Waypoint(np.array([cap[0], cap[1], top + 0.10]), yaw, CLOSE, speed=0.6),
        ]

    def _switch(self, info: dict, sign: int) -> list[Waypoint]:
        """sign +1: push the knob towards +x (turning the lightbulb on)."""
        q = info["scene"]["switch"]
        knob = self._link_pos(self.env.handles.switch) + np.array([0, 0, SWITCH_KNOB[2] / 2 + 0.004])
        travel = (SWITCH_RANGE - q if sign > 0 else q) + 0.02
        start = knob + np.array([-sign * (SWITCH_KNOB[0] / 2 + FINGER_HALF + 0.012), 0, 0])
        end = start + np.array([sign * travel, 0, 0])
        yaw = NOMINAL_YAW
        return self._up_from_here(TRANSIT_Z, yaw, CLOSE) + [
            Waypoint(np.array([start[0], start[1], 0.15]), yaw, CLOSE, tol=0.01),
            Waypoint(start, yaw, CLOSE, speed=0.6),
            Waypoint(end, yaw, CLOSE, speed=0.5, hold=2, max_wait=10),
            Waypoint(end + np.array([0, 0, 0.10]), yaw, CLOSE, speed=0.6),
        ]

    def _held_block(self, info: dict) -> str:
        held = info["robot"]["holding"]
        if len(held) != 1:
            raise TaskNotFeasible(f"{self.task or 'this task'} needs exactly one block in the gripper, holding {held}")
        return held[0]

    def _release_at(self, info: dict, block: str, xy: np.ndarray, bottom_z: float, transit: float) -> list[Waypoint]:
        """Carry the held ``block`` so that its bottom face is at ``bottom_z`` above ``xy``, open, retreat."""
        b = info["blocks"][block]
        tcp = self._tcp()
        offset = tcp - np.array(b["pos"])  # TCP relative to the block centre
        yaw = float(self.env.target_euler[2])
        target = np.array([xy[0], xy[1], bottom_z + b["size"] / 2]) + offset
        return self._up_from_here(transit, yaw, CLOSE) + [
            Waypoint(np.array([target[0], target[1], transit]), yaw, CLOSE, tol=0.01, speed=0.8),
            Waypoint(target + np.array([0, 0, 0.03]), yaw, CLOSE, speed=0.5),
            Waypoint(target, yaw, CLOSE, speed=0.3, hold=2),
            Waypoint(target, yaw, OPEN, hold=8),
            Waypoint(target + np.array([0, 0, 0.10]), yaw, OPEN, speed=0.6),
        ]

    def _place(self, info: dict, where: str) -> list[Waypoint]:
        block = self._held_block(info)
        env = self.env
        if where == "slider":
            free = "slider_left" if info["scene"]["slider"] < SLIDER_RANGE / 2 else "slider_right"
            spot = place_position(env, block, free, info["scene"]["drawer"])
            return self._release_at(info, block, spot[:2], SHELF_TOP + 0.008, SHELF_TRANSIT_Z)
        spot = place_position(env, block, "drawer", info["scene"]["drawer"])
        return self._release_at(info, block, spot[:2], 0.026 + 0.006, TRANSIT_Z)

    def _stack(self, info: dict) -> list[Waypoint]:
        block = self._held_block(info)
        targets = [b for b in BLOCKS if b != block and info["blocks"][b]["location"] == "table"
                   and info["blocks"][b]["support"] == "table"]
        if not targets:
            raise TaskNotFeasible("stack_block needs another block standing on the table")
        tcp = self._tcp()
        target = min(targets, key=lambda b: np.linalg.norm(np.array(info["blocks"][b]["pos"][:2]) - tcp[:2]))
        t = info["blocks"][target]
        top = t["pos"][2] + t["size"] / 2
        return self._release_at(info, block, np.array(t["pos"][:2]), top + 0.006, TRANSIT_Z)

    def _unstack(self, info: dict) -> list[Waypoint]:
        tops = [b for b in BLOCKS if info["blocks"][b]["support"] in BLOCKS]
        if not tops:
            raise TaskNotFeasible("unstack_block needs a block standing on another block")
        block = tops[0]
        plan, yaw, grasp = self._grasp(info, block)
        spot = self._free_table_spot(info, exclude=(block,))
        size = info["blocks"][block]["size"]
        lifted = grasp + np.array([0, 0, 0.07])
        down = np.array([spot[0], spot[1], size / 2 + 0.006]) + (grasp - np.array(info["blocks"][block]["pos"]))
        plan += [
            Waypoint(lifted, yaw, CLOSE, speed=0.4),
            Waypoint(np.array([down[0], down[1], lifted[2]]), yaw, CLOSE, speed=0.7, tol=0.01),
            Waypoint(down, yaw, CLOSE, speed=0.3, hold=2),
            Waypoint(down, yaw, OPEN, hold=8),
            Waypoint(down + np.array([0, 0, 0.10]), yaw, OPEN, speed=0.6),
        ]
        return plan

    def _free_table_spot(self, info: dict, exclude: tuple[str, ...]) -> np.ndarray:
        """The scene's table slot farthest from every other block on the table."""
        others = [np.array(info["blocks"][b]["pos"][:2]) for b in BLOCKS if b not in exclude]
        slots = [np.array(s) for s in self.env.spec.table_slots]
        return max(slots, key=lambda s: min(np.linalg.norm(s - o) for o in others) if others else 0.0)


def run_expert(env: "PlayTableEnv", expert: ScriptedExpert, task: str, max_steps: int = 360,
               extra_steps: int = 0, on_step=None) -> tuple[bool, int]:
    """Start ``task`` and step until the oracle reports it (then ``extra_steps`` more), the plan ends
    without success (then up to 10 more steps for things to settle) or ``max_steps`` pass.

    ``on_step(action, obs, info)`` is called after each step. Returns (success, steps taken)."""
    oracle = TaskOracle([task])
    start_info = env.get_info()
    expert.start(task)
    steps, success, after, idle = 0, False, 0, 0
    while steps < max_steps:
        action = expert.act()
        obs, _, _, info = env.step(action)
        steps += 1
        if on_step is not None:
            on_step(action, obs, info)
        if not success and oracle.check(task, start_info, info):
            success = True
        if success:
            if after >= extra_steps:
                break
            after += 1
        elif expert.done:
            idle += 1
            if idle > 10:
                break
    return success, steps
