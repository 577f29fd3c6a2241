"""Recording scripted demonstrations in CALVIN's on-disk format (``robobert collect``).

Work is split into *units*, one per (scene, task, index). A unit draws a random symbolic state in which
its task can be done (for ``place_*`` / ``stack_block`` the robot first lifts a table block, for
``unstack_block`` it also stacks it), runs the scripted expert through those tasks and the target task,
and then ``follow_up_tasks`` more randomly chosen feasible tasks (play-like chaining, as in CALVIN). Attempts whose
target task fails are discarded and retried with a new state; a failing follow-up task only ends the
recording at the last success. Each successful subtask becomes one language annotation (a random training
sentence of the task).

Units run in parallel worker processes and each finished unit is saved at once under
``OUT/.units/<split>/`` (so an interrupted collection resumes where it stopped); when all are done the
split folder ``OUT/<split>/`` is written in CALVIN's layout (:mod:`robobert.sim.calvin_format`):

- ``episode_XXXXXXX.npz`` per frame: ``rgb_static``, ``rgb_gripper`` (uint8), ``actions`` (absolute target:
  tcp xyz, Euler xyz, gripper), ``rel_actions`` (the executed 7-d relative action), ``robot_obs`` (15),
  ``scene_obs`` (24), optionally ``depth_static`` / ``depth_gripper``;
- ``ep_start_end_ids.npy`` (inclusive frame range of each unit's recording), ``scene_info.npy``
  (``calvin_scene_X`` -> [first, last] frame), ``lang_annotations/auto_lang_ann.npy`` with ``info.indx``,
  ``language.ann`` / ``task`` / ``emb`` ((N, 1, 384) float32: zeros, or real MiniLM sentence embeddings);
- ``object_labels_<camera>.npy`` and ``object_layout.json`` (not part of CALVIN; CALVIN readers ignore them):
  every frame's object labels, from its state, its unit's fixture layout and the cameras' matrices
  (:mod:`robobert.sim.objects`, :mod:`robobert.data.labels`).

``fixture_jitter`` / ``fixture_swap`` / ``fixture_lights_apart`` move a unit's fixtures
(:func:`robobert.sim.scenes.random_layout`) and ``random_looks`` paints a share of the units in a random look
(:func:`robobert.sim.looks.paint`; ``object_layout.json`` says which), each from a random stream of its own, so
that the states and the expert's noise of a unit are those of a recording without them. None of them is part
of CALVIN.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import shutil
import sys
from pathlib import Path
from typing import Any

import numpy as np

from robobert.config import Config, require
from robobert.files import describe_entries
from robobert.sim.calvin_format import WRITTEN_MANIFEST, save_unit, write_split
from robobert.sim.env import PlayTableEnv
from robobert.sim.experts import ScriptedExpert, TaskNotFeasible, run_expert
from robobert.sim.looks import paint
from robobert.sim.scenes import BLOCKS, MAX_JITTER, get_scene, layout_fields, random_layout
from robobert.sim.symbolic import random_state
from robobert.sim.tasks import TASKS, check_task, train_sentences
from robobert.task_model import PLAYTABLE

STATE_TRIES = 500


@dataclasses.dataclass
class CollectConfig(Config):
    """Settings of one collection run (saved as ``OUT/collect_config.json``)."""

    LEGACY_FIELDS = {"chain": "follow_up_tasks"}  # saved before follow_up_tasks had its name

    out: str = "playtable_data"
    split: str = "training"
    scenes: list[str] = dataclasses.field(default_factory=lambda: ["A", "B", "C"])
    tasks: list[str] = dataclasses.field(default_factory=lambda: list(TASKS))
    episodes_per_task: int = 4
    follow_up_tasks: int = 0  # extra random tasks chained after each unit's target task
    workers: int = 1
    seed: int = 0
    noise: float = 0.05  # std of the expert's action noise (action units)
    max_steps: int = 360  # per subtask
    attempts: int = 8  # tries per unit before giving up
    static_size: tuple[int, int] = (200, 200)
    gripper_size: tuple[int, int] = (84, 84)
    depth: bool = False
    lang_emb: str = "zeros"  # "zeros" | "minilm"
    fixture_jitter: float = 0.0  # metres; > 0: each unit moves drawer, button and switch (scenes.random_layout)
    fixture_swap: float = 0.0  # probability that a unit's button and switch trade places (scenes.random_layout)
    fixture_lights_apart: bool = False  # the LED and the lightbulb jitter on their own (scenes.random_layout)
    random_looks: float = 0.0  # probability that a unit's table and fixture bodies get a random look (looks.paint)

    def validate(self) -> None:
        require(self.split in ("training", "validation"), f"split must be training or validation, got {self.split!r}")
        require(len(self.scenes) > 0, "at least one scene")
        for s in self.scenes:
            get_scene(s)
        require(len(self.tasks) > 0, "at least one task")
        for t in self.tasks:
            check_task(t)
        require(self.episodes_per_task >= 1, "episodes_per_task must be >= 1")
        require(self.follow_up_tasks >= 0, "follow_up_tasks must be >= 0")
        require(self.workers >= 1, "workers must be >= 1")
        require(self.noise >= 0, "noise must be >= 0")
        require(self.max_steps >= 10, "max_steps must be >= 10")
        require(self.attempts >= 1, "attempts must be >= 1")
        require(0 <= self.fixture_jitter <= MAX_JITTER,
                f"fixture_jitter must be between 0 and {MAX_JITTER} m, got {self.fixture_jitter}")
        require(0 <= self.fixture_swap <= 1, f"fixture_swap is a probability in [0, 1], got {self.fixture_swap}")
        require(not self.fixture_lights_apart or self.fixture_jitter > 0,
                "fixture_lights_apart moves the lights by fixture_jitter: it needs fixture_jitter > 0")
        require(0 <= self.random_looks <= 1, f"random_looks is a probability in [0, 1], got {self.random_looks}")
        require(self.lang_emb in ("zeros", "minilm"), f"lang_emb must be zeros or minilm, got {self.lang_emb!r}")


@dataclasses.dataclass(frozen=True)
class Unit:
    scene: str
    task: str
    index: int

    @property
    def name(self) -> str:
        return f"{self.scene}_{self.task}_{self.index:04d}"

    def seed(self, base: int) -> int:
        digest = hashlib.sha256(f"{base}:{self.name}".encode()).digest()
        return int.from_bytes(digest[:4], "little")


def plan_units(cfg: CollectConfig) -> list[Unit]:
    """All units of a run, ordered by scene (so each scene's frames are contiguous), task, index."""
    return [Unit(get_scene(s).name, t, i) for s in cfg.scenes for t in cfg.tasks for i in range(cfg.episodes_per_task)]


# -- one unit -----------------------------------------------------------------------------------------
def prerequisites(task: str, state: dict, rng: np.random.Generator) -> list[str] | None:
    """Tasks to run before ``task`` from the symbolic ``state`` (None if this state does not suit it)."""
    on_table = [b for b in BLOCKS if state[b] == "table"]
    if task in ("place_in_slider", "place_in_drawer", "stack_block", "unstack_block"):
        if not on_table:
            return None
        lifted = on_table[rng.integers(len(on_table))]
        probe = dict(state, **{lifted: "grasped", "grasped": 1})
        pre = [f"lift_{lifted.split('_')[0]}_block_table"]
        if task == "unstack_block":
            return pre + ["stack_block"] if PLAYTABLE.can_attempt(probe, "stack_block") else None
        return pre if PLAYTABLE.can_attempt(probe, task) else None
    return [] if PLAYTABLE.can_attempt(state, task) else None


def prepare_state(env: Any, task: str, rng: np.random.Generator) -> list[str]:
    """Impose a random symbolic state that suits ``task`` -> the prerequisite tasks to run first."""
    for _ in range(STATE_TRIES):
        state = random_state(rng)
        pre = prerequisites(task, state, rng)
        if pre is not None:
            env.set_symbolic_state(state, seed=int(rng.integers(2**31)))
            return pre
    raise RuntimeError(f"no symbolic state found in which {task} can be done")


def run_expert_tasks(env: Any, expert: Any, tasks: list[str], max_steps: int = 360,
                     on_step=None) -> tuple[bool, list[tuple[int, int, str]]]:
    """Run ``tasks`` one after the other with the scripted expert, from the env's current state.

    -> (success of all, annotations (first step, last step, task) of the successful subtasks, steps
    counted from the first task's start); stops at the first failed or infeasible task."""
    anns: list[tuple[int, int, str]] = []
    step = 0
    for sub in tasks:
        try:
            success, n = run_expert(env, expert, sub, max_steps, extra_steps=1, on_step=on_step)
        except TaskNotFeasible:
            return False, anns
        if not success:
            return False, anns
        anns.append((step, step + n - 1, sub))
        step += n
    return True, anns


def run_demo(env: Any, expert: Any, task: str, rng: np.random.Generator, max_steps: int = 360,
             on_step=None, on_start=None) -> tuple[bool, list[tuple[int, int, str]]]:
    """From a fresh random state suiting ``task``: its prerequisites, then ``task``, with the expert.

    ``on_start(obs)`` sees the first observation, ``on_step(action, obs, info)`` every step.
    -> (success of all, annotations (first step, last step, task) of the successful subtasks)."""
    pre = prepare_state(env, task, rng)
    if on_start is not None:
        on_start(env.get_obs())
    return run_expert_tasks(env, expert, pre + [task], max_steps, on_step)


def record_unit(env: Any, unit: Unit, cfg: CollectConfig) -> dict | None:
    """Run one unit in ``env`` (a PlayTableEnv of ``unit.scene``) -> arrays + annotations, or None."""
    rng = np.random.default_rng(unit.seed(cfg.seed))
    # Its own stream, so that the states drawn below are those of a recording without these options.
    layout = random_layout(get_scene(unit.scene), np.random.default_rng([unit.seed(cfg.seed), 1]),
                           cfg.fixture_jitter, cfg.fixture_swap, cfg.fixture_lights_apart)
    if env.spec != layout:
        env.set_layout(layout)
    # a stream of its own too; an env painted by an earlier unit (or collection) gets its scene's look back
    looks = np.random.default_rng([unit.seed(cfg.seed), 2])
    painted = bool(cfg.random_looks > 0 and looks.random() < cfg.random_looks)
    paint(env, looks if painted else None)
    for _attempt in range(cfg.attempts):
        expert = ScriptedExpert(env, noise=cfg.noise, seed=int(rng.integers(2**31)))
        frames: dict[str, list[np.ndarray]] = {}
        last_obs: list[dict] = []

        def on_step(action, obs, info):
            o = last_obs[0]
            rec = {
                "rgb_static": o["rgb_obs"]["rgb_static"], "rgb_gripper": o["rgb_obs"]["rgb_gripper"],
                "rel_actions": np.asarray(action, dtype=np.float32),
                "actions": np.concatenate([env.target_pos, env.target_euler, [env.gripper_action]]).astype(np.float32),
                "robot_obs": o["robot_obs"], "scene_obs": o["scene_obs"],
            }
            if cfg.depth:
                rec["depth_static"] = o["depth_obs"]["depth_static"]
                rec["depth_gripper"] = o["depth_obs"]["depth_gripper"]
            for k, v in rec.items():
                frames.setdefault(k, []).append(v)
            last_obs[0] = obs

        ok, anns = run_demo(env, expert, unit.task, rng, cfg.max_steps, on_step,
                            on_start=lambda obs: last_obs.append(obs))
        if not ok:
            continue
        for _ in range(cfg.follow_up_tasks):
            options = [t for t in TASKS if expert.feasible(t)]
            if not options:
                break
            task = options[rng.integers(len(options))]
            begin = len(frames["rel_actions"])
            keep = {k: len(v) for k, v in frames.items()}
            success, _ = run_expert(env, expert, task, cfg.max_steps, extra_steps=1, on_step=on_step)
            if not success:
                for k, n in keep.items():
                    del frames[k][n:]
                break
            anns.append((begin, len(frames["rel_actions"]) - 1, task))
        arrays = {k: np.stack(v) for k, v in frames.items()}
        sentences = [train_sentences(t)[rng.integers(len(train_sentences(t)))] for _, _, t in anns]
        return {"arrays": arrays, "annotations": anns, "sentences": sentences, "layout": layout_fields(layout),
                "painted": painted}
    return None


# -- workers ------------------------------------------------------------------------------------------
_WORKER_ENVS: dict[tuple, Any] = {}  # one env per (scene, seed, camera sizes, depth) in a worker process


def _unit_path(cfg: CollectConfig, unit: Unit) -> Path:
    return Path(cfg.out) / ".units" / cfg.split / f"{unit.name}.npz"


def _work(args: tuple[dict, Unit]) -> tuple[str, bool, int]:
    cfg_dict, unit = args
    cfg = CollectConfig.from_dict(cfg_dict)

    key = (unit.scene, cfg.seed, tuple(cfg.static_size), tuple(cfg.gripper_size), cfg.depth)
    env = _WORKER_ENVS.get(key)
    if env is None:
        env = PlayTableEnv(unit.scene, seed=cfg.seed, static_size=tuple(cfg.static_size),
                           gripper_size=tuple(cfg.gripper_size), depth=cfg.depth)
        _WORKER_ENVS[key] = env
    result = record_unit(env, unit, cfg)
    save_unit(_unit_path(cfg, unit), result)
    return unit.name, result is not None, 0 if result is None else len(result["arrays"]["rel_actions"])


# Fields that change what a unit records: a resumed collection must keep them.
RECORDING_FIELDS = ("seed", "noise", "max_steps", "attempts", "static_size", "gripper_size", "depth",
                    "follow_up_tasks", "fixture_jitter", "fixture_swap",
                    "fixture_lights_apart", "random_looks")


def _check_resume(cfg: CollectConfig, path: Path) -> None:
    if not path.is_file():
        return
    old = CollectConfig.load(path)
    for name in RECORDING_FIELDS:
        before, now = getattr(old, name), getattr(cfg, name)
        same = tuple(before) == tuple(now) if isinstance(now, (tuple, list)) else before == now
        if not same:
            raise ValueError(f"{cfg.out} holds a {cfg.split} collection recorded with {name}={before!r}, "
                             f"now {name}={now!r}: use another output folder, or delete {cfg.out} to start over")


def _check_split_folder(root: Path, overwrite: bool) -> None:
    """Refuse to write into ``root`` when it holds files the recorder did not write (a downloaded CALVIN
    split, anything else) unless ``overwrite``; then say what goes and remove it."""
    if not root.is_dir() or not any(root.iterdir()) or (root / WRITTEN_MANIFEST).is_file():
        return
    what = "a CALVIN split" if (root / "ep_start_end_ids.npy").is_file() else "files"
    if not overwrite:
        raise ValueError(f"{root} holds {what} this recorder did not write ({describe_entries(root)}); "
                         "collect into another folder, or pass --overwrite to delete it and record anew")
    print(f"--overwrite: deleting {root} ({what}: {describe_entries(root)})", file=sys.stderr)
    shutil.rmtree(root)


def collect(cfg: CollectConfig, progress: bool = True, overwrite: bool = False) -> Path:
    """Record every pending unit (in ``cfg.workers`` processes), then write the split folder -> its path.

    Re-running with the same settings resumes (finished units are kept); more scenes, tasks or
    episodes per task add units. A split folder holding files the recorder did not write is refused
    unless ``overwrite`` (which deletes it, saying so)."""
    from tqdm import tqdm

    out = Path(cfg.out)
    _check_split_folder(out / cfg.split, overwrite)
    out.mkdir(parents=True, exist_ok=True)
    config_path = out / f"collect_config_{cfg.split}.json"
    _check_resume(cfg, config_path)
    cfg.save(config_path)
    units = plan_units(cfg)
    pending = [u for u in units if not _unit_path(cfg, u).is_file()]
    bar = tqdm(total=len(units), initial=len(units) - len(pending), desc=f"collect {cfg.split}", unit="demo",
               disable=not progress)
    jobs = [(cfg.to_dict(), u) for u in pending]
    failed = 0
    if cfg.workers == 1 or len(jobs) <= 1:
        for job in jobs:
            _, ok, _ = _work(job)
            failed += not ok
            bar.update(1)
    else:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(min(cfg.workers, len(jobs)), initializer=_init_worker) as pool:
            for _, ok, _ in pool.imap_unordered(_work, jobs):
                failed += not ok
                bar.update(1)
    bar.close()
    if failed:
        print(f"{failed} unit(s) found no successful demonstration in {cfg.attempts} attempts and were skipped")
    return write_split(Path(cfg.out) / cfg.split, [(_unit_path(cfg, u), u.scene) for u in units], cfg.lang_emb,
                       cfg.workers, progress)


def _init_worker() -> None:
    """Worker processes share 2 cores with everything else: keep native libraries single-threaded."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")


