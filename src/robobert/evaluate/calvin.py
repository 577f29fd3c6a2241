"""``--env calvin``: the real CALVIN simulator (``calvin_env``) behind the :class:`EvalEnv` protocol.

Neither ``calvin_env`` nor ``calvin_models`` is on PyPI and nothing else in robobert needs them;
this module imports them only when an adapter is built, and says how to install them otherwise
(:data:`INSTALL_HINT`, docs/evaluate.md). What comes from where:

- simulator: ``calvin_env.envs.play_table_env.get_env(split_folder, obs_space=...)``, the split's
  ``.hydra/merged_config.yaml`` describing scene, renderer and cameras. Only the RGB cameras the
  policy uses are built (:func:`select_cameras`); the others, the tactile sensor among them (it
  needs ``tacto``), are dropped and the run says so;
- camera sizes: the sizes the policy was trained on are checked against the split's cameras
  before anything is built (:func:`check_camera_sizes`);
- task oracle: ``calvin_env.envs.tasks.Tasks`` from calvin_models' ``new_playtable_tasks.yaml``;
- evaluation sentences: calvin_models' ``new_playtable_validation.yaml`` (the published ones);
- chains: calvin_models' ``get_sequences`` (:func:`calvin_chains`; robobert's identical
  :mod:`robobert.evaluate.sequences` only where calvin_models cannot be imported);
- scene of an initial state: calvin_models' ``get_env_state_for_initial_condition``, whose block
  shuffle is seeded by ``pyhash.fnv1_32``; without the real ``pyhash`` (it does not build on
  Python >= 3.11) :mod:`robobert.evaluate.fnv` stands in, equal bit for bit, registered before
  calvin_models is first imported.

:func:`check_setup` resolves all of it once, before any worker starts, and returns what it found
(recorded in ``results.json``). CALVIN's known traps are avoided by the shared loop: the policy is
reset before every subtask, actions are passed on unscaled, nothing is stepped after a success, and
the gripper value is mapped as CALVIN's own env wrapper maps it (> 0 opens, otherwise closes).
"""

from __future__ import annotations

import importlib
import subprocess
import sys
import types
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from robobert._optional import MissingDependency
from robobert.evaluate.fnv import install_pyhash_stand_in
from robobert.evaluate.sequences import EvalChain, generate_chains
from robobert.policy.configuration import PolicyConfig
from robobert.sim.tasks import eval_sentence

CALVIN_ENV_COMMIT = "797142c588c21e76717268b7b430958dbd13bf48"  # checked against; later master changes camera sizes
DEFAULT_CAMERAS = ("rgb_static", "rgb_gripper")

INSTALL_HINT = (
    "--env calvin drives CALVIN's own simulator, which is not on PyPI. Install (docs/evaluate.md):\n"
    "    pip install 'robobert[calvin]'    # numpy<2, pybullet, gym, hydra-core, omegaconf, opencv, ...\n"
    "    git clone https://github.com/mees/calvin_env.git\n"
    f"    git -C calvin_env checkout {CALVIN_ENV_COMMIT[:7]}\n"
    "    pip install --no-deps -e calvin_env      # a git checkout; no tacto (RGB cameras only)\n"
    "    git clone https://github.com/mees/calvin.git\n"
    "    pip install --no-deps -e calvin/calvin_models\n"
    "and run robobert from another folder than the one holding the checkouts."
)


def _import(name: str) -> tuple[types.ModuleType | None, str]:
    """``(module, "")`` or ``(None, why it failed)``."""
    try:
        return importlib.import_module(name), ""
    except ImportError as e:
        return None, f"{type(e).__name__}: {e}"


def require_calvin_env() -> types.ModuleType:
    """Import ``calvin_env`` or raise :class:`MissingDependency` naming the problem and :data:`INSTALL_HINT`."""
    mod, why = _import("calvin_env")
    if mod is None:
        raise MissingDependency(f"calvin_env is not installed ({why}).\n{INSTALL_HINT}")
    if getattr(mod, "__file__", None) is None:  # a folder named calvin_env on sys.path, not the package
        where = ", ".join(getattr(mod, "__path__", [])) or "?"
        raise MissingDependency(f"'import calvin_env' found the folder {where}, not the installed package: "
                                "run robobert from another folder than the one holding the calvin_env checkout")
    return mod


def calvin_models(name: str) -> tuple[types.ModuleType | None, str]:
    """Import a calvin_models module (``calvin_agent....``) with pyhash (or its stand-in) importable first."""
    install_pyhash_stand_in()
    return _import(name)


def _calvin_models_conf() -> Path | None:
    agent, _ = calvin_models("calvin_agent")
    if agent is None or not getattr(agent, "__file__", None):
        return None
    conf = Path(agent.__file__).resolve().parents[1] / "conf"
    return conf if conf.is_dir() else None


def chain_generator() -> str:
    """Which generator :func:`calvin_chains` uses here (and why, when it is not calvin_models')."""
    _, why = calvin_models("calvin_agent.evaluation.multistep_sequences")
    if not why:
        return "calvin_models get_sequences"
    return f"robobert.evaluate.sequences (calvin_models' generator not importable: {why})"


def calvin_chains(total: int) -> list[EvalChain]:
    """CALVIN's own chains (calvin_models' generator) when importable, else the project's identical procedure."""
    mod, _ = calvin_models("calvin_agent.evaluation.multistep_sequences")
    if mod is None:
        return generate_chains(total)
    return [
        EvalChain(i, dict(state), tuple(str(t) for t in seq)) for i, (state, seq) in enumerate(mod.get_sequences(total))
    ]


# --- the split's cameras -------------------------------------------------------------------------


def merged_config_path(split_folder: str | Path) -> Path:
    """``SPLIT/.hydra/merged_config.yaml``; FileNotFoundError when the folder is not a CALVIN split."""
    path = Path(split_folder) / ".hydra" / "merged_config.yaml"
    if not path.is_file():
        raise FileNotFoundError(f"{split_folder} is not a CALVIN split folder (no .hydra/merged_config.yaml)")
    return path


def split_cameras(split_folder: str | Path) -> dict[str, tuple[int, int]]:
    """The cameras a split's ``merged_config.yaml`` describes: ``{"rgb_static": (200, 200), ...}`` (height, width).

    The observation key of config entry ``cameras.NAME`` is ``rgb_NAME``, as calvin_env names it.
    """
    import yaml

    path = merged_config_path(split_folder)
    try:
        conf = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as e:
        raise ValueError(f"{path} is not valid YAML: {e}") from e
    cams = conf.get("cameras") if isinstance(conf, dict) else None
    if not isinstance(cams, dict):
        raise ValueError(f"{path} has no 'cameras' section")
    sizes: dict[str, tuple[int, int]] = {}
    for name, cam in cams.items():
        if not (isinstance(cam, dict) and isinstance(cam.get("height"), int) and isinstance(cam.get("width"), int)):
            raise ValueError(f"{path}: camera {name!r} has no integer height and width")
        sizes[f"rgb_{name}"] = (cam["height"], cam["width"])
    return sizes


def select_cameras(available: Mapping[str, Any], wanted: Sequence[str]) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """``(built, dropped)``: the ``wanted`` cameras, all of which the split must have, and the split's others."""
    missing = [c for c in wanted if c not in available]
    if missing:
        raise ValueError(f"the policy uses camera(s) {missing}; the CALVIN split has {sorted(available)}")
    built = tuple(dict.fromkeys(wanted))
    return built, tuple(c for c in available if c not in built)


def _hxw(size: Sequence[int]) -> str:
    return f"{int(size[0])}x{int(size[1])}"


def check_camera_sizes(policy_sizes: Mapping[str, Sequence[int]], env_sizes: Mapping[str, Sequence[int]]) -> None:
    """Raise ValueError (one line) unless every camera of ``policy_sizes`` renders at that (height, width) in the env.

    ``policy_sizes``: the sizes the policy was trained on, by camera (``{"rgb_static": (200, 200)}``);
    ``env_sizes``: what the environment renders (:func:`split_cameras`). Cameras the env lacks are
    :func:`select_cameras`' concern and are skipped here.
    """
    wrong = [f"{cam} {_hxw(size)} (policy) vs {_hxw(env_sizes[cam])} (CALVIN split)"
             for cam, size in policy_sizes.items()
             if cam in env_sizes and tuple(map(int, size)) != tuple(map(int, env_sizes[cam]))]
    if wrong:
        raise ValueError("camera sizes differ (height x width): " + "; ".join(wrong)
                         + "; a policy must be evaluated at the image sizes it was trained on")


def split_name(split_folder: str | Path) -> str:
    """A split's name for titles: ``task_D_D/validation``, ``calvin_debug_dataset/validation``."""
    p = Path(split_folder).resolve()
    return f"{p.parent.name}/{p.name}" if p.name in ("training", "validation") and p.parent.name else p.name


def policy_cameras(cfg: Any) -> tuple[str, ...]:
    """The cameras an evaluation needs: the checkpoint's own (``config.json``), CALVIN's two for other
    policies; the static camera too when videos are recorded (they show it)."""
    cams: tuple[str, ...] = DEFAULT_CAMERAS
    if cfg.policy == "checkpoint":
        cams = tuple(PolicyConfig.load(Path(cfg.checkpoint or "") / "config.json").cameras)
    if cfg.video_chains and "rgb_static" not in cams:
        cams += ("rgb_static",)
    return cams


def policy_camera_sizes(cfg: Any, cameras: Sequence[str]) -> dict[str, tuple[int, int]]:
    """The sizes the evaluated policy was trained on, for the cameras it uses (``cfg.static_size`` /
    ``cfg.gripper_size``; cameras of other names, and a size left None, are not checked: ``evaluate``
    fills None from the checkpoint's demonstrations before it checks)."""
    known = {cam: tuple(size) for cam, size in (("rgb_static", cfg.static_size), ("rgb_gripper", cfg.gripper_size))
             if size is not None}
    return {c: known[c] for c in cameras if c in known}


def _commit_of(package_file: str | None) -> str:
    if not package_file:
        return "unknown"
    try:
        out = subprocess.run(["git", "-C", str(Path(package_file).resolve().parent), "rev-parse", "HEAD"],
                             capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return out.stdout.strip() if out.returncode == 0 else "not a git checkout"


def check_setup(cfg: Any, announce: bool = True) -> dict[str, Any]:
    """Everything ``--env calvin`` needs, checked once before any worker starts; returns what runs.

    Raises MissingDependency (calvin_env or calvin_models missing), FileNotFoundError (not a split
    folder) or ValueError (a camera missing or of another size), each with a one-line reason. The
    returned dict (recorded in ``results.json``) names the split, the cameras built and dropped, the
    chain generator, the pyhash in use and calvin_env's commit. ``announce`` prints a short summary
    to stderr.
    """
    env_mod = require_calvin_env()
    split = Path(cfg.calvin_dataset or "")
    available = split_cameras(split)
    cameras = policy_cameras(cfg)
    built, dropped = select_cameras(available, cameras)
    check_camera_sizes(policy_camera_sizes(cfg, built), available)
    hasher = install_pyhash_stand_in()
    _, why = calvin_models("calvin_agent.evaluation.utils")
    if why:
        raise MissingDependency(f"CALVIN's scene builder (calvin_models) cannot be imported ({why}).\n{INSTALL_HINT}")
    commit = _commit_of(env_mod.__file__)
    info = {
        "split": str(split.resolve()),
        "split_name": split_name(split),
        "cameras": {c: list(available[c]) for c in built},
        "dropped_cameras": list(dropped),
        "chains": chain_generator(),
        "scenes": "calvin_models get_env_state_for_initial_condition",
        "pyhash": "pyhash" if hasher == "pyhash" else "robobert.evaluate.fnv (equal to pyhash 0.9.3)",
        "calvin_env_commit": commit,
    }
    if announce:
        note = f"; not built: {', '.join(dropped)} (the policy does not use it)" if dropped else ""
        print(f"--env calvin: {info['split_name']}, cameras {', '.join(built)}{note}; chains: {info['chains']}; "
              f"pyhash: {info['pyhash']}", file=sys.stderr)
        if commit != CALVIN_ENV_COMMIT:
            print(f"--env calvin: calvin_env is at {commit}, not the pinned {CALVIN_ENV_COMMIT[:7]}", file=sys.stderr)
    return info


def _closed_already() -> None:
    """Stands in for a closed PlayTableSimEnv's ``close``: its ``__del__`` calls close() a second time."""


class CalvinEvalEnv:
    """The real ``calvin_env`` PlayTableSimEnv as an :class:`robobert.evaluate.envs.EvalEnv`.

    Args:
        split_folder: a CALVIN split folder holding ``.hydra/merged_config.yaml`` (e.g.
            ``task_D_D/validation`` or ``calvin_debug_dataset/validation``).
        cameras: the RGB cameras to build (observation keys); the split's others are not built.
        show_gui: open PyBullet's GUI (renderer choice changes images; see CALVIN.md).

    Observations are calvin_env's: ``rgb_obs`` holds ``(H, W, 3) uint8`` images of ``cameras`` only.
    """

    def __init__(self, split_folder: str | Path, cameras: Sequence[str] = DEFAULT_CAMERAS,
                 show_gui: bool = False) -> None:
        calvin_env = require_calvin_env()
        split = Path(split_folder)
        self.cameras, self.dropped_cameras = select_cameras(split_cameras(split), cameras)
        self._utils, why = calvin_models("calvin_agent.evaluation.utils")  # pyhash (or the stand-in) first
        if self._utils is None:
            raise MissingDependency(f"CALVIN's scene builder (calvin_models) cannot be imported ({why}).\n{INSTALL_HINT}")
        import hydra
        from omegaconf import OmegaConf

        from calvin_env.envs.play_table_env import get_env

        conf = _calvin_models_conf()
        tasks_yaml = (conf / "callbacks/rollout/tasks/new_playtable_tasks.yaml") if conf else None
        if tasks_yaml is None or not tasks_yaml.is_file():
            tasks_yaml = Path(calvin_env.__file__).resolve().parents[1] / "conf/tasks/new_playtable_tasks.yaml"
        if not tasks_yaml.is_file():
            raise FileNotFoundError(f"new_playtable_tasks.yaml found neither in calvin_models nor at {tasks_yaml}")
        self.oracle = hydra.utils.instantiate(OmegaConf.load(tasks_yaml))
        self.sentences: dict[str, str] | None = None
        if conf is not None and (conf / "annotations/new_playtable_validation.yaml").is_file():
            ann = OmegaConf.load(conf / "annotations/new_playtable_validation.yaml")
            self.sentences = {str(k): str(v[0]) for k, v in ann.items()}
        # calvin_env's own way to build a subset of the split's cameras (as CALVIN's env wrapper does)
        self.env = get_env(split, obs_space={"rgb_obs": list(self.cameras), "depth_obs": []}, show_gui=show_gui)
        self._obs: dict[str, Any] | None = None

    def reset_to(self, initial_state: Mapping[str, Any], seed: int) -> dict[str, Any]:
        """CALVIN's scene for a symbolic state (its own seeded block shuffle; ``seed`` is unused)."""
        robot_obs, scene_obs = self._utils.get_env_state_for_initial_condition(dict(initial_state))
        self._obs = self.env.reset(robot_obs=robot_obs, scene_obs=scene_obs)
        return self._obs

    def get_obs(self) -> dict[str, Any]:
        self._obs = self.env.get_obs()
        return self._obs

    def step(self, action: np.ndarray):
        """One 30 Hz step with a 7-d relative action; its gripper value must be exactly -1 or +1
        (:func:`robobert.evaluate.rollout.check_action` maps it as CALVIN's env wrapper does)."""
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
        return eval_sentence(task)

    def render(self) -> np.ndarray:
        """The static camera's image (calvin_env has no separate view camera); videos scale it up."""
        obs = self._obs if self._obs is not None else self.get_obs()
        rgb = obs["rgb_obs"]
        return np.asarray(rgb["rgb_static"] if "rgb_static" in rgb else rgb[self.cameras[0]])

    def close(self) -> None:
        """Disconnect from the simulator, exactly once (``PlayTableSimEnv.__del__`` would close it again)."""
        env = getattr(self, "env", None)
        if env is None:
            return
        self.env = None
        env.close()
        env.close = _closed_already


def build_calvin_env(cfg: Any) -> CalvinEvalEnv:
    """The adapter an :class:`robobert.evaluate.runner.EvalConfig` with ``env="calvin"`` evaluates in."""
    return CalvinEvalEnv(cfg.calvin_dataset or "", cameras=policy_cameras(cfg))
