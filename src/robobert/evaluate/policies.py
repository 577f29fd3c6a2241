"""What the long-horizon loop evaluates: anything with ``reset()`` and ``act(obs, instruction)``.

Three adapters:

- :class:`CheckpointPolicy` wraps a trained :class:`robobert.policy.RoboBERTPolicy`, mapping the
  environment's observation (CALVIN's ``{"rgb_obs": {...}, "robot_obs": ...}``) to the policy's
  (``{"images": {cam: (H, W, 3) uint8}, "proprio": (P,)}``) following the policy's own config;
- :class:`ExpertPolicy` runs the play table's privileged scripted experts (it maps the evaluation
  sentence back to its task): an upper bound that checks the protocol end to end;
- :class:`NoopPolicy` does nothing (zero motion, gripper open): a lower bound that must score 0.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Protocol, Sequence, runtime_checkable

import numpy as np


@runtime_checkable
class EvalPolicy(Protocol):
    """``reset()`` before every subtask; ``act(obs, instruction) -> (A,) float`` each step."""

    def reset(self) -> None: ...

    def act(self, obs: Mapping[str, Any], instruction: str) -> np.ndarray: ...


class NoopPolicy:
    """Zero relative motion with the gripper open (+1): the do-nothing baseline."""

    def __init__(self, action_dim: int = 7) -> None:
        if action_dim < 1:
            raise ValueError(f"action_dim must be positive, got {action_dim}")
        self.action_dim = action_dim
        self.resets = 0

    def reset(self) -> None:
        self.resets += 1

    def act(self, obs: Mapping[str, Any], instruction: str) -> np.ndarray:
        action = np.zeros(self.action_dim, dtype=np.float32)
        action[-1] = 1.0
        return action


class ObservationMismatch(ValueError):
    """The environment's observations lack what the policy needs (a camera, proprioception)."""


def env_obs_to_policy_obs(
    obs: Mapping[str, Any], cameras: tuple[str, ...] | list[str], proprio: Sequence[int] = ()
) -> dict[str, Any]:
    """CALVIN's observation -> the policy's: ``{"images": {cam: (H, W, 3) uint8}, "proprio": (P,)}``.

    Raises :class:`ObservationMismatch` (a ValueError) naming a camera the environment lacks, or when
    ``robot_obs`` lacks a value of ``proprio``: the indices of ``robot_obs`` the policy takes
    (``PolicyConfig.proprio_selection``); empty: no proprioception.
    """
    rgb = obs.get("rgb_obs")
    if not isinstance(rgb, Mapping):
        raise ObservationMismatch("the environment's observation has no 'rgb_obs' dict of camera images")
    images = {}
    for cam in cameras:
        if cam not in rgb:
            raise ObservationMismatch(f"the policy expects camera {cam!r}; the environment offers {sorted(rgb)}")
        images[cam] = np.asarray(rgb[cam])
    out: dict[str, Any] = {"images": images}
    index = list(proprio)
    if index:
        robot_obs = np.asarray(obs.get("robot_obs"), dtype=np.float32).reshape(-1)
        if robot_obs.size <= max(index):
            raise ObservationMismatch(f"the policy expects robot_obs values {index}, robot_obs has {robot_obs.size}")
        out["proprio"] = robot_obs[index]
    return out


class CheckpointPolicy:
    """A :class:`robobert.policy.RoboBERTPolicy` behind the :class:`EvalPolicy` protocol.

    Args:
        policy: a loaded RoboBERTPolicy (``RoboBERTPolicy.from_pretrained(folder)``).
        device: torch device the policy runs on.
    """

    def __init__(self, policy: Any, device: str = "cpu") -> None:
        import torch

        self.policy = policy.to(device) if hasattr(policy, "to") else policy
        if hasattr(self.policy, "eval"):
            self.policy.eval()
        cfg = policy.config
        self.cameras = tuple(cfg.cameras)
        self.proprio_index = cfg.proprio_selection()
        self._torch = torch

    @classmethod
    def from_pretrained(cls, folder: str | Path, device: str = "cpu", backend: str = "torch") -> "CheckpointPolicy":
        """Load ``folder`` and run it with inference ``backend`` ("auto", "torch", "onnxruntime"; the
        onnxruntime graphs are kept in ``folder/onnx``); the backend chosen is printed to stderr."""
        import sys

        folder = Path(folder)
        if not folder.is_dir():
            raise FileNotFoundError(f"checkpoint folder not found: {folder}")
        from robobert.policy import RoboBERTPolicy

        policy = RoboBERTPolicy.from_pretrained(folder, device=device)
        policy.use_backend(backend, onnx_dir=folder / "onnx")
        print(f"inference backend: {policy.backend_description()}", file=sys.stderr, flush=True)
        return cls(policy, device=device)

    def reset(self) -> None:
        self.policy.reset()

    def act(self, obs: Mapping[str, Any], instruction: str) -> np.ndarray:
        with self._torch.inference_mode():
            action = self.policy.act(env_obs_to_policy_obs(obs, self.cameras, self.proprio_index), instruction)
        action = np.asarray(action, dtype=np.float32).reshape(-1)
        if not np.all(np.isfinite(action)):
            raise FloatingPointError(f"the policy returned a non-finite action {action} for {instruction!r}")
        return action


class ExpertPolicy:
    """The play table's scripted experts as a privileged "policy" (upper bound of the protocol).

    The sentence given to :meth:`act` is mapped back to its task through ``sentence_to_task``; the
    expert then reads the simulator's true state to plan, which no learned policy may do. When a task
    needs a free hand but the previous subtask ended with a block held, the expert first opens the
    gripper and backs off upwards; a task that stays infeasible gets idle actions (and fails by the
    step limit).

    Args:
        sim_env: the :class:`robobert.sim.PlayTableEnv` being evaluated.
        sentence_to_task: evaluation sentence -> task name.
    """

    def __init__(self, sim_env: Any, sentence_to_task: Mapping[str, str], seed: int = 0) -> None:
        from robobert.sim.experts import ScriptedExpert

        self.sim_env = sim_env
        self.sentence_to_task = dict(sentence_to_task)
        self._expert = ScriptedExpert(sim_env, noise=0.0, seed=seed)
        self._task: str | None = None
        self._idle = False
        self._release = 0
        self.infeasible: list[str] = []

    @classmethod
    def for_env(cls, env: Any, seed: int = 0) -> "ExpertPolicy":
        """Experts for a :class:`robobert.evaluate.envs.PlayTableEvalEnv`."""
        sim_env = getattr(env, "env", None)
        if sim_env is None or not hasattr(env, "tasks"):
            raise TypeError("the scripted experts need the built-in play table (PlayTableEvalEnv)")
        table = {env.eval_sentence(t): t for t in env.tasks}
        if len(table) != len(env.tasks):
            raise ValueError("two tasks share an evaluation sentence: the expert could not tell them apart")
        return cls(sim_env, table, seed)

    RELEASE_STEPS = 16  # open the gripper and back off upwards before re-planning

    def reset(self) -> None:
        self._task = None
        self._idle = False
        self._release = 0

    def _try_start(self, task: str) -> bool:
        from robobert.sim.experts import TaskNotFeasible

        try:
            self._expert.start(task)
            return True
        except TaskNotFeasible:
            return False

    def act(self, obs: Mapping[str, Any], instruction: str) -> np.ndarray:
        task = self.sentence_to_task.get(instruction)
        if task is None:
            raise KeyError(f"the expert knows no task for the sentence {instruction!r}")
        if task != self._task:
            self._task, self._idle, self._release = task, False, 0
            if not self._try_start(task):
                # a subtask ends the moment the oracle reports it, possibly with a block still held
                # (a rotation, a lift); a task that needs a free hand then starts by letting go
                held = int(self.sim_env.get_symbolic_state().get("grasped", 0))
                self._release = self.RELEASE_STEPS if held else 0
                self._idle = not held
                if not held:
                    self.infeasible.append(task)
        if self._release:
            self._release -= 1
            up = 0.0 if self._release >= self.RELEASE_STEPS // 2 else 1.0
            if self._release == 0 and not self._try_start(task):
                self.infeasible.append(task)
                self._idle = True
            return np.array([0, 0, up, 0, 0, 0, 1.0], dtype=np.float32)
        if self._idle:  # hold still, gripper as it is
            return np.array([0, 0, 0, 0, 0, 0, float(self.sim_env.gripper_action)], dtype=np.float32)
        return np.asarray(self._expert.act(obs), dtype=np.float32)
