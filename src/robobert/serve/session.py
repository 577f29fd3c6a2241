"""One connected robot's state on the server: its instruction, observation history and action queue.

No torch here: a session only keeps numpy frames and checks them against the policy's config
(:class:`robobert.policy.PolicyConfig`); the :mod:`robobert.serve.engine` turns its observation window
into actions.
"""

from __future__ import annotations

import collections
import dataclasses
import itertools
import logging
import time
from typing import Any, Mapping

import numpy as np

from robobert.policy.configuration import PolicyConfig
from robobert.policy.session import History
from robobert.serve.protocol import BAD_REQUEST, Observation, ProtocolError

_session_ids = itertools.count(1)
log = logging.getLogger(__name__)


def policy_info(policy: PolicyConfig, image_sizes: Mapping[str, tuple[int, int]] | None = None) -> dict[str, Any]:
    """The ``policy`` field of the ``hello`` reply: what a robot must send and what it gets back, read from
    the policy's config.

    cameras: camera names the policy expects, each frame ``(H, W, 3)`` uint8.
    action_dim: A; n_obs_steps: To; horizon: T; n_action_steps: Ta.
    proprio_dim: P (0 when the policy takes no proprioception); proprio_indices: which values of CALVIN's
        ``robot_obs`` those P are (``PolicyConfig.proprio_selection``), for a robot that records that layout.
    gripper_index: action dimension binarised to +-1 (None: none).
    image_sizes: camera -> [H, W] the policy expects (:func:`robobert.serve.engine.expected_camera_sizes`);
        empty: not known, not checked.
    """
    return {"cameras": list(policy.cameras), "action_dim": policy.action_dim, "n_obs_steps": policy.n_obs_steps,
            "horizon": policy.horizon, "n_action_steps": policy.n_action_steps, "proprio_dim": policy.proprio_dim,
            "proprio_indices": list(policy.proprio_selection()), "gripper_index": policy.gripper_index,
            "image_sizes": {k: [int(v[0]), int(v[1])] for k, v in (image_sizes or {}).items()}}


def _bad(message: str) -> ProtocolError:
    return ProtocolError(BAD_REQUEST, message)


@dataclasses.dataclass
class _Frame:
    images: dict[str, np.ndarray]   # camera -> (H, W, 3) uint8
    proprio: np.ndarray | None      # (P,) float32
    timestamp: float                # seconds, robot clock


class RobotSession:
    """State of one connected robot, serving the policy configured by ``policy``.

    ``image_sizes``: camera -> (H, W) the policy expects, the sizes of its demonstrations unless the server
    was told otherwise; other sizes are served (the policy resizes) with a warning in the log, once per
    session and camera. Empty: not known, not checked.

    ``history`` holds the last ``n_obs_steps`` frames (a :class:`robobert.policy.session.History`, padded at
    the start of an episode by repeating its first frame); ``queue`` the planned ``(timestamp, action)``
    pairs not yet handed out by ``act`` requests. A changed instruction or a reset clears the queue
    (a new instruction re-plans); a reset also clears the history.
    """

    def __init__(self, policy: PolicyConfig, control_period: float, instruction: str | None = None,
                 image_sizes: Mapping[str, tuple[int, int]] | None = None):
        self.id = next(_session_ids)
        self.policy = policy
        self.image_sizes = {k: (int(v[0]), int(v[1])) for k, v in (image_sizes or {}).items()}
        self.control_period = control_period
        self.instruction = instruction
        self.history: History = History(policy.n_obs_steps)
        self.queue: collections.deque[tuple[float, np.ndarray]] = collections.deque()
        self.image_shapes: dict[str, tuple[int, int]] = {}
        self.size_warnings: dict[str, tuple[int, int]] = {}  # camera -> the other size it was warned about
        self.chunks_served = 0
        self.requests = 0

    # -- state changes -------------------------------------------------------------------------
    def reset(self, instruction: str | None = None) -> None:
        """Forget the observation history, the planned actions and the image sizes."""
        self.history.clear()
        self.queue.clear()
        self.image_shapes.clear()
        if instruction is not None:
            self.instruction = instruction

    def set_instruction(self, instruction: str | None) -> bool:
        """Switch to ``instruction`` (None keeps the current one); True if it changed (queue cleared)."""
        if instruction is None or instruction == self.instruction:
            return False
        self.instruction = instruction
        self.queue.clear()
        return True

    def require_instruction(self) -> str:
        if not self.instruction:
            raise _bad("no instruction yet: send one in 'hello', 'reset' or this request")
        return self.instruction

    # -- observations --------------------------------------------------------------------------
    def check(self, obs: Observation) -> None:
        """Check camera names, image sizes and proprioception against the policy and the session."""
        expected, got = set(self.policy.cameras), set(obs.images)
        missing, unknown = sorted(expected - got), sorted(map(str, got - expected))
        if missing:
            raise _bad(f"missing camera(s) {missing}; the policy expects {list(self.policy.cameras)}")
        if unknown:
            raise _bad(f"unknown camera(s) {unknown}; the policy expects {list(self.policy.cameras)}")
        for cam, img in obs.images.items():
            hw = tuple(img.shape[1:3])
            known = self.image_shapes.get(cam)
            if known is not None and known != hw:
                raise _bad(f"camera {cam!r} sends {hw[0]}x{hw[1]} images but this session started with "
                           f"{known[0]}x{known[1]}; send 'reset' to change resolution")
            expected = self.image_sizes.get(cam)
            if expected is not None and hw != tuple(expected) and cam not in self.size_warnings:
                self.size_warnings[cam] = hw
                log.warning("session %d: camera %r sends %dx%d images, the policy expects %dx%d (its "
                            "demonstrations'): it resizes them, but they are not the pictures it learned from",
                            self.id, cam, hw[0], hw[1], expected[0], expected[1])
        if self.policy.proprio_dim:
            if obs.proprio is None:
                raise _bad(f"the policy needs 'observation.proprio' with {self.policy.proprio_dim} values per frame")
            if obs.proprio.shape[1] != self.policy.proprio_dim:
                raise _bad(f"observation.proprio has {obs.proprio.shape[1]} values per frame; "
                           f"the policy expects {self.policy.proprio_dim}")
        elif obs.proprio is not None:
            raise _bad("this policy takes no proprioception: leave 'observation.proprio' out")

    def add(self, obs: Observation, now: float | None = None) -> float:
        """Append the frames newer than the latest one kept; return the newest frame's timestamp.

        Frames without timestamps are stamped with the server's clock ``now`` (newest) and
        ``control_period`` apart. Re-sent frames (timestamp not newer than the last kept) are skipped,
        so a client may always send its last ``n_obs_steps`` frames.
        """
        self.check(obs)
        k = obs.num_frames
        if obs.timestamps is None:
            now = time.time() if now is None else now
            stamps = now - self.control_period * np.arange(k - 1, -1, -1, dtype=np.float64)
        else:
            stamps = obs.timestamps
        last = self.history[-1].timestamp if self.history else -np.inf
        for i in range(k):
            if stamps[i] <= last:
                continue
            images = {cam: np.array(img[i]) for cam, img in obs.images.items()}
            proprio = None if obs.proprio is None else np.array(obs.proprio[i])
            self.history.push(_Frame(images, proprio, float(stamps[i])))
        for cam, img in obs.images.items():
            self.image_shapes[cam] = tuple(img.shape[1:3])
        return float(stamps[-1])

    def window(self) -> tuple[dict[str, np.ndarray], np.ndarray | None, float]:
        """The policy's input: images camera -> ``(To, H, W, 3)`` uint8, proprio ``(To, P)`` or None,
        and the newest frame's timestamp (the start of an episode is padded by :class:`History`)."""
        if not self.history:
            raise _bad("no observation received yet")
        frames = list(self.history)
        images = {cam: np.stack([f.images[cam] for f in frames]) for cam in self.policy.cameras}
        proprio = None
        if self.policy.proprio_dim:
            proprio = np.stack([f.proprio for f in frames]).astype(np.float32)
        return images, proprio, frames[-1].timestamp

    # -- actions -------------------------------------------------------------------------------
    def timestamps_for(self, obs_timestamp: float, n: int) -> np.ndarray:
        """``(n,)`` float64: when each action of a chunk planned at ``obs_timestamp`` is due."""
        return obs_timestamp + self.control_period * np.arange(n, dtype=np.float64)

    def enqueue(self, actions: np.ndarray, timestamps: np.ndarray) -> None:
        self.queue.clear()
        self.queue.extend(zip(timestamps.tolist(), actions))

    def pop_action(self) -> tuple[float, np.ndarray]:
        return self.queue.popleft()

    def drop_stale(self, now: float) -> int:
        """Drop queued actions due more than half a control period before ``now``; return how many."""
        n = 0
        while self.queue and self.queue[0][0] < now - 0.5 * self.control_period:
            self.queue.popleft()
            n += 1
        return n
