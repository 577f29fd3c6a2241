"""``--env calvin``: the real CALVIN simulator (``calvin_env``) behind the :class:`EvalEnv` protocol.

Neither ``calvin_env`` nor ``calvin_models`` is on PyPI and nothing else in robobert needs them;
this module imports them only when an adapter is built, and says how to install them otherwise
(:data:`INSTALL_HINT`). What comes from where:

- simulator: ``calvin_env.envs.play_table_env.get_env(split_folder)`` (the split's
  ``.hydra/merged_config.yaml`` describes scene and cameras);
- task oracle: ``calvin_env.envs.tasks.Tasks`` built from ``new_playtable_tasks.yaml``
  (calvin_models' copy when installed, else calvin_env's);
- evaluation sentences: calvin_models' ``new_playtable_validation.yaml`` (the published ones);
  without calvin_models the project's own held-out sentences (``robobert.sim.tasks``);
- chains: calvin_models' ``get_sequences`` when installed, else :mod:`robobert.evaluate.sequences`
  (the same procedure);
- scene of an initial state: calvin_models' ``get_env_state_for_initial_condition`` (it needs
  the ``pyhash`` package, which does not build on Python >= 3.11: a pure-Python FNV-1 32-bit hash
  with the same values stands in when it is missing).

CALVIN's known traps are avoided by the shared loop: the policy is reset before every subtask,
actions are passed on unscaled, and nothing is stepped after a subtask succeeds.
"""

from __future__ import annotations

import importlib
import sys
import types
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from robobert._optional import MissingDependency
from robobert.evaluate.sequences import EvalChain

INSTALL_HINT = (
    "--env calvin drives CALVIN's own simulator, which is not on PyPI. Install it from its git checkout:\n"
    "    git clone --recursive https://github.com/mees/calvin_env.git\n"
    "    pip install -e calvin_env/tacto && pip install -e calvin_env\n"
    "and, for CALVIN's own chains, oracle configuration, evaluation sentences and initial scenes:\n"
    "    git clone --recursive https://github.com/mees/calvin.git\n"
    "    pip install -e calvin/calvin_models\n"
    "(see docs/evaluate.md)."
)


def _import(name: str) -> types.ModuleType | None:
    try:
        return importlib.import_module(name)
    except ImportError:
        return None


def require_calvin_env() -> types.ModuleType:
    """Import ``calvin_env`` or raise :class:`MissingDependency` with :data:`INSTALL_HINT`."""
    try:
        return importlib.import_module("calvin_env")
    except ImportError as e:
        raise MissingDependency(f"calvin_env is not installed ({e}).\n{INSTALL_HINT}") from e


def fnv1_32(data: bytes | str) -> int:
    """FNV-1 32-bit hash (multiply, then xor), the value ``pyhash.fnv1_32()`` returns."""
    if isinstance(data, str):
        data = data.encode("utf-8")
    h = 0x811C9DC5
    for byte in data:
        h = (h * 0x01000193) & 0xFFFFFFFF
        h ^= byte
    return h


def install_pyhash_shim() -> None:
    """Make ``import pyhash; pyhash.fnv1_32()`` work when the real package is missing."""
    if _import("pyhash") is not None:
        return
    shim = types.ModuleType("pyhash")
    shim.fnv1_32 = lambda: fnv1_32  # type: ignore[attr-defined]
    shim.__doc__ = "robobert's pure-Python stand-in for pyhash.fnv1_32"
    sys.modules["pyhash"] = shim


def _calvin_models_conf() -> Path | None:
    agent = _import("calvin_agent")
    if agent is None or not getattr(agent, "__file__", None):
        return None
    conf = Path(agent.__file__).resolve().parents[1] / "conf"
    return conf if conf.is_dir() else None


def calvin_chains(total: int) -> list[EvalChain]:
    """CALVIN's own chains (calvin_models' generator) when installed, else the project's identical procedure."""
    mod = _import("calvin_agent.evaluation.multistep_sequences")
    if mod is None:
        from robobert.evaluate.sequences import generate_chains

        return generate_chains(total)
    return [
        EvalChain(i, dict(state), tuple(str(t) for t in seq)) for i, (state, seq) in enumerate(mod.get_sequences(total))
    ]


class CalvinEvalEnv:
    """The real ``calvin_env`` PlayTableSimEnv as an :class:`robobert.evaluate.envs.EvalEnv`.

    Args:
        split_folder: a CALVIN split folder holding ``.hydra/merged_config.yaml`` (e.g.
            ``task_D_D/validation`` or ``calvin_debug_dataset/validation``).
        show_gui: open PyBullet's GUI (renderer choice changes images; see CALVIN.md).
    """

    def __init__(self, split_folder: str | Path, show_gui: bool = False) -> None:
        calvin_env = require_calvin_env()
        split = Path(split_folder)
        if not (split / ".hydra" / "merged_config.yaml").is_file():
            raise FileNotFoundError(f"{split} is not a CALVIN split folder (no .hydra/merged_config.yaml)")
        from omegaconf import OmegaConf
        import hydra

        from calvin_env.envs.play_table_env import get_env

        self.env = get_env(split, show_gui=show_gui)
        conf = _calvin_models_conf()
        env_conf = Path(calvin_env.__file__).resolve().parents[1] / "conf"
        tasks_yaml = None
        for candidate in ([conf / "callbacks/rollout/tasks/new_playtable_tasks.yaml"] if conf else []) + [
            env_conf / "tasks/new_playtable_tasks.yaml"
        ]:
            if candidate.is_file():
                tasks_yaml = candidate
                break
        if tasks_yaml is None:
            raise FileNotFoundError(f"new_playtable_tasks.yaml found neither in calvin_models nor in {env_conf}")
        self.oracle = hydra.utils.instantiate(OmegaConf.load(tasks_yaml))
        self.sentences: dict[str, str] | None = None
        if conf is not None and (conf / "annotations/new_playtable_validation.yaml").is_file():
            ann = OmegaConf.load(conf / "annotations/new_playtable_validation.yaml")
            self.sentences = {str(k): str(v[0]) for k, v in ann.items()}
        self._obs: dict[str, Any] | None = None

    def reset_to(self, initial_state: Mapping[str, Any], seed: int) -> dict[str, Any]:
        """CALVIN's scene for a symbolic state (its own seeded block shuffle; ``seed`` is unused)."""
        install_pyhash_shim()
        utils = _import("calvin_agent.evaluation.utils")
        if utils is None:
            raise MissingDependency(
                "building CALVIN's scene from a symbolic initial state needs calvin_models.\n" + INSTALL_HINT
            )
        robot_obs, scene_obs = utils.get_env_state_for_initial_condition(dict(initial_state))
        self._obs = self.env.reset(robot_obs=robot_obs, scene_obs=scene_obs)
        return self._obs

    def get_obs(self) -> dict[str, Any]:
        self._obs = self.env.get_obs()
        return self._obs

    def step(self, action: np.ndarray):
        obs, reward, done, info = self.env.step(np.asarray(action, dtype=np.float64))
        self._obs = obs
        return obs, reward, done, info

    def get_info(self) -> dict[str, Any]:
        return self.env.get_info()

    def task_success(self, task: str, start_info: dict, info: dict) -> bool:
        return len(self.oracle.get_task_info_for_set(start_info, info, {task})) > 0

    def eval_sentence(self, task: str) -> str:
        if self.sentences is not None:
            if task not in self.sentences:
                raise KeyError(f"CALVIN's validation annotations have no sentence for {task!r}")
            return self.sentences[task]
        from robobert.sim.tasks import eval_sentence

        return eval_sentence(task)

    def render(self) -> np.ndarray:
        """The static camera's image (calvin_env has no separate view camera); videos scale it up."""
        obs = self._obs if self._obs is not None else self.get_obs()
        return np.asarray(obs["rgb_obs"]["rgb_static"])

    def close(self) -> None:
        close = getattr(self.env, "close", None)
        if close is not None:
            close()
