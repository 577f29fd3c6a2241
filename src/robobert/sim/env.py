"""``PlayTableEnv``: the built-in play table behind CALVIN's simulator interface.

PyBullet in DIRECT mode (no display, no GPU), 240 Hz physics, 30 Hz control (8 physics steps per
``step``). Actions follow CALVIN: a 7-vector is relative (xyz in [-1, 1] scaled by 0.02 m, Euler
xyz in [-1, 1] scaled by 0.05 rad, added to the stored *target* pose; gripper -1 close / +1 open),
a 3-tuple ``((x, y, z), (ex, ey, ez), gripper)`` is an absolute target. The target is solved with
inverse kinematics every control step.

Observation dict: ``{"rgb_obs": {"rgb_static": (200, 200, 3) uint8, "rgb_gripper": (84, 84, 3) uint8},
"depth_obs": {...} (only with ``depth=True``), "robot_obs": (15,) float32, "scene_obs": (24,) float32}``.

``robot_obs``: tcp xyz (3), tcp Euler xyz (3), gripper width (1), 7 arm joints, last gripper action.
``scene_obs``: slider, drawer, button, switch, lightbulb, led, then red, blue, pink block (xyz, Euler xyz).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from robobert.config import Config, require, require_image_size
from robobert.sim import symbolic
from robobert.sim.assets import (BULB_OFF, BULB_ON, LED_OFF, LED_ON, SceneHandles, build_scene)
from robobert.sim.cameras import VIEW_SIZE, Cameras
from robobert.sim.robot import DOWN_EULER, FINGER_OPEN, PandaArm
from robobert.sim.scenes import BLOCKS, BUTTON_TRAVEL, SWITCH_RANGE, SceneSpec, get_scene, same_look

POS_SCALE = 0.02  # metres per unit of relative action
ORN_SCALE = 0.05  # radians per unit of relative action
PHYSICS_HZ = 240
CONTROL_HZ = 30
WORKSPACE_LOW = np.array([-0.60, 0.05, 0.0])
WORKSPACE_HIGH = np.array([0.60, 0.85, 0.55])


class ActionError(ValueError):
    """An action of the wrong length or type, with NaN/inf values or a gripper value other than +-1."""


@dataclasses.dataclass
class EnvConfig(Config):
    """Settings of one :class:`PlayTableEnv`. Image sizes are (height, width)."""

    scene: str = "A"
    static_size: tuple[int, int] = (200, 200)
    gripper_size: tuple[int, int] = (84, 84)
    render: bool = True  # False: observations carry no images (fast expert runs)
    depth: bool = False
    gripper_force: float = 30.0
    settle_steps: int = 24  # physics steps after imposing a state

    def validate(self) -> None:
        get_scene(self.scene)
        require_image_size("static_size", self.static_size)
        require_image_size("gripper_size", self.gripper_size)
        require(self.gripper_force > 0, "gripper_force must be > 0")
        require(self.settle_steps >= 0, "settle_steps must be >= 0")


def _parse_action(action: Any) -> tuple[str, np.ndarray, np.ndarray, float]:
    """-> ("rel"|"abs", xyz (3,), euler (3,), gripper) or ActionError."""
    if isinstance(action, (tuple, list)) and len(action) == 3 and np.ndim(action[0]) == 1:
        try:
            pos = np.asarray(action[0], dtype=np.float64)
            orn = np.asarray(action[1], dtype=np.float64)
            grip = float(np.asarray(action[2]).reshape(()))
        except (TypeError, ValueError) as e:
            raise ActionError(f"absolute action must be ((x, y, z), (ex, ey, ez), gripper): {e}") from None
        if pos.shape != (3,) or orn.shape not in ((3,), (4,)):
            raise ActionError(f"absolute action needs a 3-d position and 3-d Euler angles, got {pos.shape} and {orn.shape}")
        kind = "abs"
    else:
        try:
            vec = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise ActionError(f"action must be a 7-vector of numbers: {e}") from None
        if vec.shape != (7,):
            raise ActionError(f"relative action must have shape (7,), got {vec.shape}")
        pos, orn, grip = vec[:3], vec[3:6], float(vec[6])
        kind = "rel"
    if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(orn)) and np.isfinite(grip)):
        raise ActionError(f"action contains NaN or inf: {action!r}")
    if grip not in (-1.0, 1.0):
        raise ActionError(f"gripper action must be exactly -1 (close) or +1 (open), got {grip}")
    return kind, pos, orn, grip


class PlayTableEnv:
    """The play table of scene ``scene`` ("A".."D", default "A" or ``config.scene``); ``seed`` drives the
    random initial states of ``reset()``; keyword ``overrides`` change fields of :class:`EnvConfig`."""

    def __init__(self, scene: str | None = None, seed: int = 0, config: EnvConfig | None = None, **overrides: Any):
        import pybullet as p
        import pybullet_data

        if config is None:
            cfg = EnvConfig(scene=scene or "A", **overrides)
        else:
            cfg = config.replace(**overrides) if overrides else config
            if scene is not None:
                cfg = cfg.replace(scene=scene)
        self.config: EnvConfig = cfg
        self.spec: SceneSpec = get_scene(cfg.scene)
        self.p = p
        self.client = p.connect(p.DIRECT)
        p.setGravity(0, 0, -9.81, physicsClientId=self.client)
        p.setTimeStep(1.0 / PHYSICS_HZ, physicsClientId=self.client)
        self.handles: SceneHandles = build_scene(p, self.client, self.spec, pybullet_data.getDataPath())
        self._names = self.handles.body_names()
        self.arm = PandaArm(p, self.client, self.handles.robot, cfg.gripper_force)
        self.cameras = Cameras(p, self.client, cfg.static_size, cfg.gripper_size)
        self._set_fixture_dynamics()
        self.rng = np.random.default_rng(seed)
        self.target_pos = np.zeros(3)
        self.target_euler = DOWN_EULER.copy()
        self.gripper_action = 1.0
        self.led = 0
        self._button_down = False
        self._shown_led = self._shown_bulb = -1
        self.reset()

    # -- life cycle -------------------------------------------------------------------------
    def close(self) -> None:
        if self.client is not None:
            self.p.disconnect(physicsClientId=self.client)
            self.client = None

    def __enter__(self) -> "PlayTableEnv":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass

    def _check_open(self) -> None:
        if self.client is None:
            raise RuntimeError("this PlayTableEnv is closed; create a new one")

    @property
    def scene(self) -> str:
        return self.spec.name

    def set_layout(self, spec: SceneSpec) -> None:
        """Move the drawer, button, LED, switch and lightbulb to where ``spec`` (this scene with another
        fixture layout, see :func:`robobert.sim.scenes.random_layout`) puts them. Fixture joints keep their
        values; call ``reset`` (or impose a state) afterwards."""
        self._check_open()
        if not same_look(self.spec, spec):
            raise ValueError(f"set_layout: {spec.name!r} is not scene {self.spec.name} with its fixtures moved")
        p, c, h = self.p, self.client, self.handles
        for uid, xy in ((h.drawer, spec.drawer_xy), (h.button, spec.button_xy), (h.led, spec.led_xy),
                        (h.switch, spec.switch_xy), (h.lightbulb, spec.lightbulb_xy)):
            _, orn = p.getBasePositionAndOrientation(uid, physicsClientId=c)
            p.resetBasePositionAndOrientation(uid, (xy[0], xy[1], 0.0), orn, physicsClientId=c)
        self.spec = spec

    # -- CALVIN's interface -----------------------------------------------------------------
    def reset(self, robot_obs: np.ndarray | None = None, scene_obs: np.ndarray | None = None) -> dict:
        """Reset to the given ``robot_obs`` (15,) / ``scene_obs`` (24,); a missing part is drawn at random
        (scene: a random valid symbolic state from ``self.rng``; robot: the neutral pose)."""
        self._check_open()
        if scene_obs is None:
            state = symbolic.random_state(self.rng)
            symbolic.impose(self, state, seed=int(self.rng.integers(2**31)))
        else:
            symbolic.apply_scene_obs(self, scene_obs)
        if robot_obs is not None:
            self._apply_robot_obs(robot_obs)
        elif scene_obs is not None:
            self.reset_robot()
        self.p.performCollisionDetection(physicsClientId=self.client)
        return self.get_obs()

    def step(self, action: Any) -> tuple[dict, float, bool, dict]:
        """Apply one 30 Hz action (see the module docstring) -> (obs, reward 0.0, done False, info)."""
        self._check_open()
        kind, pos, orn, grip = _parse_action(action)
        if kind == "rel":
            pos, orn = np.clip(pos, -1, 1), np.clip(orn, -1, 1)
            self.target_pos = self.target_pos + pos * POS_SCALE
            self.target_euler = self.target_euler + orn * ORN_SCALE
        else:
            self.target_pos = pos.copy()
            self.target_euler = np.array(self.p.getEulerFromQuaternion(orn)) if orn.shape == (4,) else orn.copy()
        self.target_pos = np.clip(self.target_pos, WORKSPACE_LOW, WORKSPACE_HIGH)
        self.gripper_action = grip
        q = self.arm.inverse_kinematics(self.target_pos, self.target_euler)
        self.arm.command_joints(q)
        self.arm.command_gripper(grip)
        self.step_physics(PHYSICS_HZ // CONTROL_HZ)
        return self.get_obs(), 0.0, False, self.get_info()

    def step_physics(self, n: int) -> None:
        """Run ``n`` 240 Hz physics steps, updating the LED (button edge) and lightbulb (switch position)."""
        p, c = self.p, self.client
        for _ in range(n):
            p.stepSimulation(physicsClientId=c)
            button = p.getJointState(self.handles.button, 0, physicsClientId=c)[0]
            if not self._button_down and button < -0.6 * BUTTON_TRAVEL:
                self._button_down = True
                self.led = 1 - self.led
            elif self._button_down and button > -0.3 * BUTTON_TRAVEL:
                self._button_down = False
        self._update_lights()

    def get_obs(self) -> dict:
        obs: dict[str, Any] = {"rgb_obs": {}, "robot_obs": self.robot_obs(), "scene_obs": self.scene_obs()}
        if self.config.render:
            static, sdepth = self.cameras.static(self.config.depth)
            gripper, gdepth = self.cameras.gripper(*self.arm.hand_pose(), depth=self.config.depth)
            obs["rgb_obs"] = {"rgb_static": static, "rgb_gripper": gripper}
            if self.config.depth:
                obs["depth_obs"] = {"depth_static": sdepth, "depth_gripper": gdepth}
        return obs

    def render(self) -> dict[str, np.ndarray]:
        """Both camera images, whatever ``config.render`` says."""
        static, _ = self.cameras.static()
        gripper, _ = self.cameras.gripper(*self.arm.hand_pose())
        return {"rgb_static": static, "rgb_gripper": gripper}

    def render_view(self, size: tuple[int, int] = VIEW_SIZE) -> np.ndarray:
        """The table as a person would see it, ``(H, W, 3) uint8`` for ``size`` = (H, W): a render-only
        camera (:meth:`robobert.sim.cameras.Cameras.view`) that no observation contains."""
        self._check_open()
        require_image_size("size", size)
        return self.cameras.view(tuple(size))

    def get_info(self) -> dict:
        """What the task oracle needs (plain Python values):
        ``{"scene_name", "robot": {"tcp_pos", "tcp_euler", "gripper_width", "gripper_action", "contacts", "holding"},
        "scene": {"slider", "drawer", "button", "switch", "led", "lightbulb"},
        "blocks": {name: {"pos", "orn" (quaternion xyzw), "euler", "size", "contacts", "support", "location"}}}``.
        ``contacts`` are names ("robot", "table", "slider", "slider_door", "drawer", "drawer_housing", "button",
        "switch", block names); ``support`` is what the block rests on (or None), ``location`` its symbolic place."""
        return symbolic.read_info(self)

    # -- symbolic state -----------------------------------------------------------------------
    def get_symbolic_state(self) -> dict:
        """CALVIN's symbolic state read from the physics (see :mod:`robobert.sim.symbolic`)."""
        return symbolic.symbolic_from_info(self.get_info())

    def set_symbolic_state(self, state: dict, seed: int = 0) -> dict:
        """Build the scene from a symbolic state (robot in the neutral pose) -> observation."""
        symbolic.impose(self, symbolic.validate_state(state), seed=seed)
        return self.get_obs()

    # -- proprioception -------------------------------------------------------------------------
    def robot_obs(self) -> np.ndarray:
        pos, euler = self.arm.tcp_pose()
        return np.concatenate([pos, euler, [self.arm.gripper_width()], self.arm.joint_positions(),
                               [self.gripper_action]]).astype(np.float32)

    def scene_obs(self) -> np.ndarray:
        p, c, h = self.p, self.client, self.handles
        joints = [p.getJointState(uid, 0, physicsClientId=c)[0] for uid in (h.shelf, h.drawer, h.button, h.switch)]
        out = joints + [float(self.lightbulb), float(self.led)]
        for name in BLOCKS:
            pos, orn = p.getBasePositionAndOrientation(h.blocks[name], physicsClientId=c)
            out += list(pos) + list(p.getEulerFromQuaternion(orn))
        return np.array(out, dtype=np.float32)

    @property
    def lightbulb(self) -> int:
        return int(self.p.getJointState(self.handles.switch, 0, physicsClientId=self.client)[0] > SWITCH_RANGE / 2)

    # -- helpers ------------------------------------------------------------------------------
    def reset_robot(self, joints: np.ndarray | None = None, gripper_open: bool = True) -> None:
        """Put the arm in ``joints`` (default: the neutral pose) and reset the stored target to its TCP."""
        q = self.arm.neutral_joints if joints is None else np.asarray(joints, dtype=np.float64)
        self.arm.reset_joints(q, 2 * FINGER_OPEN if gripper_open else 0.0)
        self.gripper_action = 1.0 if gripper_open else -1.0
        self.arm.command_gripper(self.gripper_action)
        self.target_pos, self.target_euler = self.arm.tcp_pose()

    def _apply_robot_obs(self, robot_obs: np.ndarray) -> None:
        ro = np.asarray(robot_obs, dtype=np.float64)
        if ro.shape != (15,) or not np.all(np.isfinite(ro)):
            raise ValueError(f"robot_obs must be 15 finite numbers, got shape {ro.shape}")
        self.arm.reset_joints(ro[7:14], ro[6])
        self.gripper_action = 1.0 if ro[14] > 0 else -1.0
        self.arm.command_gripper(self.gripper_action)
        self.target_pos, self.target_euler = ro[:3].copy(), ro[3:6].copy()

    def _set_fixture_dynamics(self) -> None:
        p, c, h = self.p, self.client, self.handles
        for uid, force in ((h.shelf, 3.0), (h.drawer, 3.0), (h.switch, 1.5)):
            p.setJointMotorControl2(uid, 0, p.VELOCITY_CONTROL, targetVelocity=0, force=force, physicsClientId=c)
        p.setJointMotorControl2(h.button, 0, p.POSITION_CONTROL, targetPosition=0.0, positionGain=0.05,
                                force=4.0, physicsClientId=c)
        p.changeDynamics(h.table, -1, lateralFriction=0.6, physicsClientId=c)
        for uid in h.blocks.values():
            p.changeDynamics(uid, -1, lateralFriction=1.0, spinningFriction=0.001, rollingFriction=0.0,
                             physicsClientId=c)

    def _update_lights(self) -> None:
        p, c, h = self.p, self.client, self.handles
        if self.led != self._shown_led:
            p.changeVisualShape(h.led, -1, rgbaColor=LED_ON if self.led else LED_OFF, physicsClientId=c)
            self._shown_led = self.led
        bulb = self.lightbulb
        if bulb != self._shown_bulb:
            p.changeVisualShape(h.lightbulb, 0, rgbaColor=BULB_ON if bulb else BULB_OFF,
                                physicsClientId=c)
            self._shown_bulb = bulb
