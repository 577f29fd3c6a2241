"""Symbolic scene state of the play table (CALVIN's): read from the physics and imposed on it.

A symbolic state is ``{"led": 0|1, "lightbulb": 0|1, "slider": "left"|"right", "drawer": "open"|"closed",
"red_block": LOC, "blue_block": LOC, "pink_block": LOC, "grasped": 0|1}`` with LOC one of "table",
"slider_left", "slider_right", "drawer" (read back also "grasped" for a block held in the fingers; a block
standing on another block has the location of the block beneath it).

Imposing a state puts the fixtures at their end positions (slider left = door over the left half of the
shelf), blocks on the table on the scene's table slots with a seeded shuffle, position jitter
(+-1 cm) and yaw noise (+-20 deg), blocks on the shelf or in the drawer at the centre of that place,
and the robot in its neutral pose with the gripper open; then the physics settles for a moment.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from robobert.sim.assets import TRAY_HALF
from robobert.sim.scenes import (BLOCKS, DRAWER_OPEN, SHELF_DEPTH, SHELF_LENGTH, SHELF_TOP, SLIDER_RANGE,
                                 SLIDER_Y, SWITCH_RANGE)

if TYPE_CHECKING:
    from robobert.sim.env import PlayTableEnv

LOCATIONS = ("table", "slider_left", "slider_right", "drawer")
FIXTURE_VALUES = {"led": (0, 1), "lightbulb": (0, 1), "slider": ("left", "right"), "drawer": ("open", "closed")}
DRAWER_OPEN_THRESHOLD = 0.10  # joint value above which the drawer counts as open
TABLE_JITTER = 0.01
YAW_NOISE = 0.35
_SURFACES = {"table", "slider", "drawer"}
_FINGERS = {9, 10}


class SymbolicStateError(ValueError):
    """A symbolic state with a missing key, an unknown value or an impossible arrangement."""


def validate_state(state: dict) -> dict:
    """Check ``state`` and return a normalised copy ("grasped" defaults to 0)."""
    if not isinstance(state, dict):
        raise SymbolicStateError(f"a symbolic state is a dict, got {type(state).__name__}")
    known = set(FIXTURE_VALUES) | set(BLOCKS) | {"grasped"}
    unknown = set(state) - known
    if unknown:
        raise SymbolicStateError(f"unknown key(s) {sorted(unknown)} in symbolic state; known: {sorted(known)}")
    out: dict[str, Any] = {}
    for key, values in FIXTURE_VALUES.items():
        if key not in state:
            raise SymbolicStateError(f"symbolic state lacks {key!r}")
        if state[key] not in values:
            raise SymbolicStateError(f"symbolic state {key}={state[key]!r} is not one of {values}")
        out[key] = int(state[key]) if key in ("led", "lightbulb") else state[key]
    for block in BLOCKS:
        if block not in state:
            raise SymbolicStateError(f"symbolic state lacks {block!r}")
        if state[block] not in LOCATIONS:
            raise SymbolicStateError(f"symbolic state {block}={state[block]!r} is not one of {LOCATIONS}")
        out[block] = state[block]
    if state.get("grasped", 0) not in (0, False):
        raise SymbolicStateError("a state with a grasped block cannot be imposed (grasped must be 0)")
    out["grasped"] = 0
    for place, most in (("slider_left", 1), ("slider_right", 1), ("drawer", 1)):
        n = sum(out[b] == place for b in BLOCKS)
        if n > most:
            raise SymbolicStateError(f"at most {most} block(s) fit in {place}, the state puts {n} there")
    return out


def random_state(rng: np.random.Generator, drawer_blocks: bool = True) -> dict:
    """A random valid symbolic state (each block: table 60%, slider sides 15% each, drawer 10%)."""
    places = list(LOCATIONS) if drawer_blocks else list(LOCATIONS[:3])
    probs = np.array([0.6, 0.15, 0.15, 0.1][: len(places)])
    while True:
        state = {"led": int(rng.integers(2)), "lightbulb": int(rng.integers(2)),
                 "slider": ("left", "right")[rng.integers(2)], "drawer": ("open", "closed")[rng.integers(2)],
                 "grasped": 0}
        for block in BLOCKS:
            state[block] = places[rng.choice(len(places), p=probs / probs.sum())]
        try:
            return validate_state(state)
        except SymbolicStateError:
            continue


def place_position(env: "PlayTableEnv", block: str, location: str, drawer_joint: float) -> np.ndarray:
    """Centre (3,) of ``block`` standing at the middle of a shelf half or of the drawer tray."""
    spec = env.spec
    size = spec.block_size[block]
    if location in ("slider_left", "slider_right"):
        sign = -1 if location == "slider_left" else 1
        return np.array([spec.slider_x + sign * SHELF_LENGTH / 4, SLIDER_Y + 0.02, SHELF_TOP + size / 2 + 0.002])
    if location == "drawer":
        return np.array([spec.drawer_xy[0], spec.drawer_xy[1] - drawer_joint, 0.002 + 0.012 + size / 2 + 0.002])
    raise ValueError(location)


def impose(env: "PlayTableEnv", state: dict, seed: int) -> None:
    """Build the scene of a validated symbolic ``state`` (see the module docstring)."""
    p, c, h = env.p, env.client, env.handles
    rng = np.random.default_rng(seed)
    slider = SLIDER_RANGE if state["slider"] == "left" else 0.0
    drawer = DRAWER_OPEN if state["drawer"] == "open" else 0.0
    switch = SWITCH_RANGE if state["lightbulb"] else 0.0
    for uid, q in ((h.shelf, slider), (h.drawer, drawer), (h.button, 0.0), (h.switch, switch)):
        p.resetJointState(uid, 0, q, 0.0, physicsClientId=c)
    env.led, env._button_down = int(state["led"]), False
    env.reset_robot()
    slots = env.spec.table_slots
    order = rng.permutation(len(slots))
    on_table = [b for b in BLOCKS if state[b] == "table"]
    for i, block in enumerate(BLOCKS):
        size = env.spec.block_size[block]
        if state[block] == "table":
            x, y = slots[order[on_table.index(block)]]
            x, y = x + rng.uniform(-TABLE_JITTER, TABLE_JITTER), y + rng.uniform(-TABLE_JITTER, TABLE_JITTER)
            pos = np.array([x, y, size / 2 + 0.001])
            yaw = rng.uniform(-YAW_NOISE, YAW_NOISE)
        else:
            pos = place_position(env, block, state[block], drawer)
            yaw = rng.uniform(-0.1, 0.1)
        p.resetBasePositionAndOrientation(h.blocks[block], pos.tolist(), p.getQuaternionFromEuler((0, 0, yaw)),
                                          physicsClientId=c)
        p.resetBaseVelocity(h.blocks[block], (0, 0, 0), (0, 0, 0), physicsClientId=c)
    env.step_physics(env.config.settle_steps)


def block_poses(scene_obs: np.ndarray) -> dict[str, np.ndarray]:
    """The blocks' poses in a CALVIN ``scene_obs`` ``(..., 24)``: ``{block: (..., 6)}`` (xyz, Euler xyz),
    the red, blue and pink block at 6:12, 12:18, 18:24 after the six fixture values."""
    so = np.asarray(scene_obs)
    if so.shape[-1] != 24:
        raise ValueError(f"scene_obs must have 24 values in its last axis, got shape {so.shape}")
    return {block: so[..., 6 + 6 * i: 12 + 6 * i] for i, block in enumerate(BLOCKS)}


def apply_scene_obs(env: "PlayTableEnv", scene_obs: np.ndarray) -> None:
    """Set the fixtures and blocks to a CALVIN ``scene_obs`` (24,); the lightbulb follows the switch position."""
    so = np.asarray(scene_obs, dtype=np.float64)
    if so.shape != (24,) or not np.all(np.isfinite(so)):
        raise ValueError(f"scene_obs must be 24 finite numbers, got shape {so.shape}")
    p, c, h = env.p, env.client, env.handles
    for uid, q in zip((h.shelf, h.drawer, h.button, h.switch), so[:4]):
        p.resetJointState(uid, 0, float(q), 0.0, physicsClientId=c)
    env.led, env._button_down = int(round(so[5])), False
    for block, pose in block_poses(so).items():
        p.resetBasePositionAndOrientation(h.blocks[block], pose[:3].tolist(), p.getQuaternionFromEuler(pose[3:].tolist()),
                                          physicsClientId=c)
        p.resetBaseVelocity(h.blocks[block], (0, 0, 0), (0, 0, 0), physicsClientId=c)
    env._update_lights()


def _contact_name(env: "PlayTableEnv", body: int, link: int) -> str:
    h = env.handles
    if body == h.shelf:
        return "slider" if link == -1 else "slider_door"
    if body == h.drawer:
        return "drawer_housing" if link == -1 else "drawer"
    return env._names.get(body, f"body{body}")


def read_info(env: "PlayTableEnv") -> dict:
    """The info dict of :meth:`PlayTableEnv.get_info` (contacts from the last physics step)."""
    p, c, h = env.p, env.client, env.handles
    tcp_pos, tcp_euler = env.arm.tcp_pose()
    robot_contacts = sorted({_contact_name(env, cp[2], cp[4]) for cp in p.getContactPoints(bodyA=h.robot, physicsClientId=c)
                             if cp[2] != h.robot and cp[8] < 0.002})
    scene = {
        "slider": p.getJointState(h.shelf, 0, physicsClientId=c)[0],
        "drawer": p.getJointState(h.drawer, 0, physicsClientId=c)[0],
        "button": p.getJointState(h.button, 0, physicsClientId=c)[0],
        "switch": p.getJointState(h.switch, 0, physicsClientId=c)[0],
        "led": int(env.led),
        "lightbulb": int(env.lightbulb),
    }
    blocks: dict[str, dict] = {}
    holding = []
    for block in BLOCKS:
        uid = h.blocks[block]
        pos, orn = p.getBasePositionAndOrientation(uid, physicsClientId=c)
        size = env.spec.block_size[block]
        contacts, fingers, support_force = set(), set(), {}
        for cp in p.getContactPoints(bodyA=uid, physicsClientId=c):
            if cp[8] > 0.002:
                continue
            name = _contact_name(env, cp[2], cp[4])
            contacts.add(name)
            if cp[2] == h.robot:
                fingers.add(cp[4])
            elif cp[7][2] > 0.7 and cp[6][2] < pos[2] - 0.3 * size:
                support_force[name] = support_force.get(name, 0.0) + cp[9] + 1e-6
        support = max(support_force, key=support_force.get) if support_force else None
        held = _FINGERS <= fingers
        if held:
            holding.append(block)
        blocks[block] = {"pos": list(pos), "orn": list(orn), "euler": list(p.getEulerFromQuaternion(orn)),
                         "size": size, "contacts": sorted(contacts), "support": support, "held": held}
    for block in BLOCKS:
        blocks[block]["location"] = _location(env, block, blocks, scene["drawer"])
    return {
        "scene_name": env.spec.name,
        "robot": {"tcp_pos": list(tcp_pos), "tcp_euler": list(tcp_euler), "gripper_width": env.arm.gripper_width(),
                  "gripper_action": float(env.gripper_action), "contacts": robot_contacts, "holding": holding},
        "scene": scene,
        "blocks": blocks,
    }


def _location(env: "PlayTableEnv", block: str, blocks: dict, drawer_joint: float, depth: int = 0) -> str:
    info = blocks[block]
    support = info["support"]
    x, y, z = info["pos"]
    spec = env.spec
    if support == "table":
        return "table"
    if support == "slider":
        return "slider_left" if x < spec.slider_x else "slider_right"
    if support == "drawer":
        return "drawer"
    if support in BLOCKS and depth < len(BLOCKS):
        return _location(env, support, blocks, drawer_joint, depth + 1)
    if info["held"]:
        return "grasped"
    # Not resting on anything known (falling, tilted against a wall): decide by where it is.
    tray_y = spec.drawer_xy[1] - drawer_joint
    if abs(x - spec.drawer_xy[0]) < TRAY_HALF and abs(y - tray_y) < TRAY_HALF and z < 0.1:
        return "drawer"
    if abs(x - spec.slider_x) < SHELF_LENGTH / 2 and abs(y - SLIDER_Y) < SHELF_DEPTH / 2 and z > SHELF_TOP:
        return "slider_left" if x < spec.slider_x else "slider_right"
    return "table"


def symbolic_from_info(info: dict) -> dict:
    """The symbolic state of an info dict (see the module docstring)."""
    scene = info["scene"]
    state: dict[str, Any] = {
        "led": int(scene["led"]),
        "lightbulb": int(scene["lightbulb"]),
        "slider": "left" if scene["slider"] > SLIDER_RANGE / 2 else "right",
        "drawer": "open" if scene["drawer"] > DRAWER_OPEN_THRESHOLD else "closed",
    }
    for block in BLOCKS:
        state[block] = info["blocks"][block]["location"]
    state["grasped"] = int(bool(info["robot"]["holding"]))
    return state


def task_state(info: dict) -> dict:
    """The state :mod:`robobert.task_model` reasons with: :func:`symbolic_from_info` with the blocks of a
    stack named ``stacked_top`` (standing on another block) and ``stacked_bottom`` (carrying one)."""
    state = symbolic_from_info(info)
    for block in BLOCKS:
        support = info["blocks"][block]["support"]
        if support in BLOCKS and state[block] != "grasped":
            state[block], state[support] = "stacked_top", "stacked_bottom"
    return state
