"""The environment protocol of the long-horizon loop, and the built-in play table's adapter.

Any benchmark plugs into :func:`robobert.evaluate.rollout.run_chain` by offering :class:`EvalEnv`:

- ``reset_to(initial_state, seed) -> obs``: build the scene from a symbolic initial state (robot in
  its fixed neutral pose; ``seed`` drives the small shuffle of block positions);
- ``get_obs() -> obs`` and ``step(action) -> (obs, reward, done, info)`` (CALVIN's signature);
- ``get_info() -> info``: what the task oracle compares;
- ``task_success(task, start_info, info) -> bool``: the oracle's verdict for one task;
- ``eval_sentence(task) -> str``: the instruction given to the policy for that task;
- ``render() -> (H, W, 3) uint8``: the scene as a person would see it, for rollout videos (never given
  to the policy; the play table renders a separate camera, CALVIN's adapter its static camera);
  ``close()``.

Observations follow CALVIN: ``{"rgb_obs": {"rgb_static": (200, 200, 3) uint8, "rgb_gripper":
(84, 84, 3) uint8}, "robot_obs": (15,) float32, "scene_obs": (24,) float32}``; actions are
7-d relative in [-1, 1] with the gripper exactly -1 or +1.
"""

from __future__ import annotations

from typing import Any, Mapping, Protocol, runtime_checkable

import numpy as np

from robobert.task_model import PLAYTABLE, SymbolicModel

Obs = dict[str, Any]
Info = dict[str, Any]


@runtime_checkable
class EvalEnv(Protocol):
    """What the long-horizon loop needs from an environment (see the module docstring)."""

    def reset_to(self, initial_state: Mapping[str, Any], seed: int) -> Obs: ...

    def get_obs(self) -> Obs: ...

    def step(self, action: np.ndarray) -> tuple[Obs, float, bool, Info]: ...

    def get_info(self) -> Info: ...

    def task_success(self, task: str, start_info: Info, info: Info) -> bool: ...

    def eval_sentence(self, task: str) -> str: ...

    def render(self) -> np.ndarray: ...

    def close(self) -> None: ...


def playtable_protocol() -> SymbolicModel:
    """The symbolic protocol of the built-in table: CALVIN's restricted to the tasks it supports (the
    model its experts and recorder ask too)."""
    return PLAYTABLE


class PlayTableEvalEnv:
    """The built-in PyBullet play table (``robobert.sim``) behind the :class:`EvalEnv` protocol.

    Args:
        scene: scene variant "A".."D" (evaluation conventionally runs on the unseen "D").
        seed: seed of the simulator (rendering noise, physics randomisation if any).
        static_size, gripper_size: camera image sizes (height, width), as the training data's.
        view_size: (height, width) of :meth:`render`, the render-only camera of the videos.
    """

    def __init__(self, scene: str = "D", seed: int = 0, static_size: tuple[int, int] = (200, 200),
                 gripper_size: tuple[int, int] = (84, 84), view_size: tuple[int, int] = (360, 480)) -> None:
        # pybullet and the task oracle: loaded when a play table is built, not for `robobert --help`
        from robobert.sim import PlayTableEnv
        from robobert.sim import tasks as sim_tasks
        from robobert.sim.oracle import TaskOracle

        self.scene = scene
        self.env = PlayTableEnv(scene=scene, seed=seed, static_size=tuple(static_size),
                                gripper_size=tuple(gripper_size))
        self.oracle = TaskOracle()
        self.view_size = tuple(view_size)
        self._tasks = sim_tasks
        self._obs: Obs | None = None

    @property
    def tasks(self) -> tuple[str, ...]:
        return tuple(self._tasks.TASKS)

    def reset_to(self, initial_state: Mapping[str, Any], seed: int) -> Obs:
        """Build the scene of ``initial_state`` (robot neutral, blocks shuffled with ``seed``)."""
        self._obs = self.env.set_symbolic_state(dict(initial_state), seed)
        return self._obs

    def get_obs(self) -> Obs:
        if self._obs is None:
            raise RuntimeError("get_obs() before reset_to()")
        return self._obs

    def step(self, action: np.ndarray) -> tuple[Obs, float, bool, Info]:
        obs, reward, done, info = self.env.step(action)
        self._obs = obs
        return obs, reward, done, info

    def get_info(self) -> Info:
        return self.env.get_info()

    def task_success(self, task: str, start_info: Info, info: Info) -> bool:
        return task in self.oracle.completed(start_info, info)

    def eval_sentence(self, task: str) -> str:
        return self._tasks.eval_sentence(task)

    def render(self) -> np.ndarray:
        """The render-only view of the table (``view_size``); the observations are not touched."""
        return self.env.render_view(self.view_size)

    def close(self) -> None:
        close = getattr(self.env, "close", None)
        if close is not None:
            close()
