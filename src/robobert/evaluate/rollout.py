"""The long-horizon rollout of one chain, as CALVIN's protocol prescribes.

For a chain (initial symbolic state + 5 tasks): build the scene once with ``env.reset_to`` (robot in
its neutral pose); then for each subtask, in order:

1. reset the policy's internal state (observation history and action queue) -- before EVERY
   subtask, not once per chain as the official RoboBERT script does;
2. record ``start_info = env.get_info()``;
3. give the policy that task's evaluation sentence and step at most ``max_steps`` (360) times;
4. the subtask succeeds as soon as the oracle, comparing ``start_info`` with the current info,
   reports the task -- no extra steps afterwards (nor any pose rescaling of the actions);

the chain stops at its first failure. The result counts the consecutive successes (0..5).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import numpy as np

from robobert.evaluate.envs import EvalEnv
from robobert.evaluate.policies import EvalPolicy
from robobert.evaluate.sequences import EvalChain

EP_LEN = 360

FrameSink = Callable[[np.ndarray, str], None]


@dataclass
class SubtaskResult:
    """One subtask's outcome: the task, its sentence, success, and the steps it took (<= max_steps)."""

    task: str
    sentence: str
    success: bool
    steps: int

    def to_dict(self) -> dict[str, Any]:
        return {"task": self.task, "sentence": self.sentence, "success": self.success, "steps": self.steps}


@dataclass
class ChainResult:
    """One chain's outcome: its index in the fixed list, its tasks, and the subtasks it attempted."""

    index: int
    initial_state: Mapping[str, Any]
    tasks: tuple[str, ...]
    subtasks: list[SubtaskResult] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def successes(self) -> int:
        """Consecutive successes from the start (the chain stops at the first failure): 0..len(tasks)."""
        n = 0
        for sub in self.subtasks:
            if not sub.success:
                break
            n += 1
        return n

    def to_dict(self) -> dict[str, Any]:
        return {
            "index": self.index,
            "initial_state": dict(self.initial_state),
            "tasks": list(self.tasks),
            "successes": self.successes,
            "subtasks": [s.to_dict() for s in self.subtasks],
            "seconds": round(self.seconds, 3),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "ChainResult":
        subs = [SubtaskResult(s["task"], s["sentence"], bool(s["success"]), int(s["steps"])) for s in data["subtasks"]]
        out = cls(int(data["index"]), dict(data["initial_state"]), tuple(data["tasks"]), subs, float(data.get("seconds", 0)))
        if "successes" in data and int(data["successes"]) != out.successes:
            raise ValueError(f"chain {out.index}: stored successes {data['successes']} disagree with its subtasks")
        return out


def check_action(action: np.ndarray, task: str) -> np.ndarray:
    """Validate a policy's action: finite, 1-D; the gripper (last value) becomes +1 (open) when it is
    above 0 and -1 (close) otherwise, 0 included, as CALVIN's own env wrapper maps it."""
    action = np.asarray(action, dtype=np.float32).reshape(-1)
    if action.size == 0 or not np.all(np.isfinite(action)):
        raise FloatingPointError(f"policy returned an invalid action {action!r} during {task!r}")
    action = action.copy()
    action[-1] = 1.0 if action[-1] > 0 else -1.0
    return action


def run_subtask(
    env: EvalEnv, policy: EvalPolicy, task: str, max_steps: int = EP_LEN, frame_sink: FrameSink | None = None
) -> SubtaskResult:
    """Roll out one subtask from the environment's current state (the protocol's steps 1-4)."""
    sentence = env.eval_sentence(task)
    obs = env.get_obs()
    policy.reset()
    start_info = env.get_info()
    if frame_sink is not None:
        frame_sink(env.render(), sentence)
    for step in range(1, max_steps + 1):
        action = check_action(policy.act(obs, sentence), task)
        obs, _, _, info = env.step(action)
        if frame_sink is not None:
            frame_sink(env.render(), sentence)
        if env.task_success(task, start_info, info):
            return SubtaskResult(task, sentence, True, step)
    return SubtaskResult(task, sentence, False, max_steps)


def run_chain(
    env: EvalEnv,
    policy: EvalPolicy,
    chain: EvalChain,
    max_steps: int = EP_LEN,
    scene_seed: int | None = None,
    frame_sink: FrameSink | None = None,
) -> ChainResult:
    """Evaluate one chain: build its initial scene, then its subtasks until the first failure.

    Args:
        scene_seed: seed of the scene construction (block shuffle); defaults to the chain's index.
        frame_sink: called with ``(frame (H, W, 3) uint8, sentence)`` after every step (videos).
    """
    if max_steps < 1:
        raise ValueError(f"max_steps must be positive, got {max_steps}")
    t0 = time.perf_counter()
    env.reset_to(chain.initial_state, chain.index if scene_seed is None else scene_seed)
    result = ChainResult(chain.index, dict(chain.initial_state), tuple(chain.tasks))
    for task in chain.tasks:
        sub = run_subtask(env, policy, task, max_steps, frame_sink)
        result.subtasks.append(sub)
        if not sub.success:
            break
    result.seconds = time.perf_counter() - t0
    return result
