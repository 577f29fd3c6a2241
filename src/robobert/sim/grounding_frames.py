"""Grounding frames: labelled still frames of the play table in random fixture layouts, without an expert.

Not part of the paper or of CALVIN. The grounding objective (:mod:`robobert.policy.grounding`) teaches the
vision encoder where each named object is; trained on demonstrations alone, its labels say "the button
is at this scene's button place", and a from-scratch encoder learns the places, not the looks (the study
in docs/results/2026-12-17-grounding.md). These frames break that tie: each one puts a training scene's
fixtures somewhere else (:func:`robobert.sim.scenes.random_layout`: the button and the switch trade places
with probability ``swap``, every fixture moves by up to ``jitter`` metres; half of the frames get a random
table tint and fixture colour, :func:`robobert.sim.looks.paint`, so that a look no training scene has is not a new thing),
draws a random symbolic state
(blocks, LED, lightbulb), sets the drawer, the sliding door and the switch to random joint values and
puts the arm in a random pose (half of them with the hand above a random object, so the wrist camera sees
it up close), then renders both cameras and computes the labels (:func:`robobert.sim.objects.frame_labels`);
a label whose pixel shows the arm is marked not in view (:func:`hide_behind_arm`).
No physics runs and no expert acts: a frame costs about 11 ms on one core (2026-12-17, 96 + 84 px).

``robobert grounding-frames OUT --scenes A,B,C --frames 20000`` writes a folder (:mod:`robobert.data.grounding_frames`
reads it) of ``rgb_<camera>.npy`` ``(N, H, W, 3) uint8``, ``labels_<camera>.npy`` ``(N, K, 3) float32`` and
``manifest.json``. Rendering goes shard by shard into ``OUT.partial``; an interrupted run resumes from its
finished shards, and ``OUT`` appears only complete.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from robobert.config import Config, require, require_image_size
from robobert.data.grounding_frames import FRAMES_FORMAT, FRAMES_VERSION, GroundingFrames, MANIFEST
from robobert.data.labels import label_key
from robobert.files import atomic_write_bytes, atomic_write_json, is_owned, mark_owned, writing_folder
from robobert.sim.scenes import (DRAWER_RANGE, MAX_JITTER, SLIDER_RANGE, SWITCH_RANGE, get_scene, random_layout)
from robobert.sim.looks import paint
from robobert.task_model import GRIPPER, OBJECTS, SCENE_OBJECTS

CAMERAS = ("rgb_static", "rgb_gripper")
SHARD_FRAMES = 200
PARTIAL_KIND = "grounding-frames-partial"
# Where the random hand goes (metres): a box over the table, or this high above a random object.
HAND_LOW, HAND_HIGH = np.array([-0.50, 0.10, 0.06]), np.array([0.50, 0.72, 0.45])
ABOVE_OBJECT = (0.04, 0.22)
NEAR_OBJECT = 0.5  # share of frames with the hand above an object


@dataclasses.dataclass
class GroundingFramesConfig(Config):
    """Settings of one ``robobert grounding-frames`` run (saved in the folder's manifest)."""

    scenes: list[str] = dataclasses.field(default_factory=lambda: ["A", "B", "C"])
    frames: int = 20000
    static_size: tuple[int, int] = (96, 96)
    gripper_size: tuple[int, int] = (84, 84)
    fixture_jitter: float = MAX_JITTER  # metres each fixture moves at most (scenes.random_layout)
    fixture_swap: float = 0.5  # probability that the button and the switch trade places
    lights_apart: bool = False  # the LED and the lightbulb move on their own, not with their fixtures
    random_colours: float = 0.5  # probability that a frame's table tint and fixture colour are drawn at random
    seed: int = 0
    workers: int = 1

    def validate(self) -> None:
        require(len(self.scenes) > 0, "grounding frames need at least one scene")
        for s in self.scenes:
            get_scene(s)
        require(self.frames >= 1, f"frames must be >= 1, got {self.frames}")
        require_image_size("static_size", self.static_size)
        require_image_size("gripper_size", self.gripper_size)
        require(0 <= self.fixture_jitter <= MAX_JITTER,
                f"fixture_jitter must be between 0 and {MAX_JITTER} m, got {self.fixture_jitter}")
        require(0 <= self.fixture_swap <= 1, f"fixture_swap is a probability in [0, 1], got {self.fixture_swap}")
        require(0 <= self.random_colours <= 1,
                f"random_colours is a probability in [0, 1], got {self.random_colours}")
        require(self.workers >= 1, f"workers must be >= 1, got {self.workers}")

    @property
    def sizes(self) -> dict[str, tuple[int, int]]:
        return {"rgb_static": tuple(self.static_size), "rgb_gripper": tuple(self.gripper_size)}

    @property
    def n_shards(self) -> int:
        return -(-self.frames // SHARD_FRAMES)

    def shard_frames(self, shard: int) -> int:
        return min(SHARD_FRAMES, self.frames - shard * SHARD_FRAMES)


def random_frame(env: Any, base: Any, rng: np.random.Generator, jitter: float, swap: float,
                 sizes: dict[str, tuple[int, int]], colours: float = 0.0, lights_apart: bool = False
                 ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Rearrange ``env`` (a :class:`~robobert.sim.env.PlayTableEnv` of scene ``base``) at random (with
    probability ``colours`` in random colours too, :func:`paint`) and render it -> (images
    ``{camera: (H, W, 3) uint8}``, labels ``{camera: (K, 3) float32}``)."""
    from robobert.sim import symbolic
    from robobert.sim.objects import frame_labels, object_points

    env.set_layout(random_layout(base, rng, jitter, swap, lights_apart))
    paint(env, rng if rng.random() < colours else None)
    symbolic.impose(env, symbolic.random_state(rng), seed=int(rng.integers(2**31)))
    p, c, h = env.p, env.client, env.handles
    for uid, hi in ((h.shelf, SLIDER_RANGE), (h.drawer, DRAWER_RANGE), (h.switch, SWITCH_RANGE)):
        p.resetJointState(uid, 0, float(rng.uniform(0.0, hi)), 0.0, physicsClientId=c)
    env._update_lights()
    if rng.random() < NEAR_OBJECT:
        point = object_points(env.spec, env.scene_obs())[int(rng.integers(len(SCENE_OBJECTS)))]
        target = point + np.array([*rng.uniform(-0.05, 0.05, 2), rng.uniform(*ABOVE_OBJECT)])
        target = np.clip(target, HAND_LOW, HAND_HIGH)
    else:
        target = rng.uniform(HAND_LOW, HAND_HIGH)
    euler = env.target_euler + np.array([*rng.uniform(-0.35, 0.35, 2), rng.uniform(-1.2, 1.2)])
    env.arm.reset_joints(env.arm.inverse_kinematics(target, euler), float(rng.uniform(0.0, 0.08)))
    rendered = env.cameras.with_masks(*env.arm.hand_pose())
    labels = frame_labels(env.spec, env.scene_obs(), env.robot_obs(), sizes)
    for cam in sizes:
        hide_behind_arm(labels[cam], rendered[cam][1], env.handles.robot)
    return {cam: rendered[cam][0] for cam in sizes}, labels


def hide_behind_arm(labels: np.ndarray, ids: np.ndarray, robot: int) -> np.ndarray:
    """Mark in place the in-view labels ``(K, 3)`` (rows of ``OBJECTS``) whose pixel shows the arm (body
    ``robot`` in the id mask ``ids`` ``(H, W)``) as not in view (state 0): a random pose often hides an object,
    and a target on the arm would teach the readout the arm. The gripper's own row is the arm, and stays."""
    h, w = ids.shape
    for k, row in enumerate(labels):
        if row[2] == 1.0 and OBJECTS[k] != GRIPPER:
            x, y = min(int(row[0]), w - 1), min(int(row[1]), h - 1)
            if ids[y, x] == robot:
                row[2] = 0.0
    return labels


_ENVS: dict[tuple, Any] = {}  # one env per (scene, sizes) in a process


def render_shard(cfg: GroundingFramesConfig, shard: int) -> dict[str, np.ndarray]:
    """The frames of shard ``shard`` (its own seed; frame ``i`` of the run is in scene ``scenes[i % S]``)
    -> ``{"rgb_<cam>": (n, H, W, 3), "labels_<cam>": (n, K, 3), "scene": (n,) uint8}``."""
    from robobert.sim.env import PlayTableEnv

    rng = np.random.default_rng([cfg.seed, shard])
    out: dict[str, list] = {k: [] for cam in CAMERAS for k in (cam, label_key(cam))}
    out["scene"] = []
    for j in range(cfg.shard_frames(shard)):
        index = (shard * SHARD_FRAMES + j) % len(cfg.scenes)
        name = get_scene(cfg.scenes[index]).name
        key = (name, tuple(cfg.static_size), tuple(cfg.gripper_size))
        if key not in _ENVS:
            _ENVS[key] = PlayTableEnv(name, seed=cfg.seed, static_size=tuple(cfg.static_size),
                                      gripper_size=tuple(cfg.gripper_size))
        images, labels = random_frame(_ENVS[key], get_scene(name), rng, cfg.fixture_jitter, cfg.fixture_swap,
                                      cfg.sizes, cfg.random_colours, cfg.lights_apart)
        for cam in CAMERAS:
            out[cam].append(images[cam])
            out[label_key(cam)].append(labels[cam])
        out["scene"].append(index)
    return {k: np.stack(v).astype(np.uint8 if k in (*CAMERAS, "scene") else np.float32) for k, v in out.items()}


def _shard_path(partial: Path, shard: int) -> Path:
    return partial / f"shard_{shard:05d}.npz"


def _work(args: tuple[dict, int, str]) -> int:
    cfg_dict, shard, partial = args
    cfg = GroundingFramesConfig.from_dict(cfg_dict)
    arrays = render_shard(cfg, shard)
    import io

    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(_shard_path(Path(partial), shard), buf.getvalue())
    return shard


def _init_worker() -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")


def _prepare_partial(partial: Path, cfg: GroundingFramesConfig) -> None:
    """Create ``partial`` or check that it holds shards of this very run (else refuse, keeping it)."""
    settings = partial / "config.json"
    if partial.exists():
        if not is_owned(partial, PARTIAL_KIND):
            raise FileExistsError(f"{partial} exists and was not left by robobert grounding-frames; "
                                  "move it away or choose another output folder")
        old = json.loads(settings.read_text()) if settings.is_file() else None
        if old != cfg.to_dict():
            raise ValueError(f"{partial} holds an interrupted run with other settings ({old}); "
                             "delete it or render with the same settings to resume")
        return
    partial.mkdir(parents=True)
    mark_owned(partial, PARTIAL_KIND)
    atomic_write_json(settings, cfg.to_dict())


def render_grounding_frames(cfg: GroundingFramesConfig, out: str | Path, progress: bool = True,
                            overwrite: bool = False) -> GroundingFrames:
    """Render ``cfg.frames`` labelled frames into the folder ``out`` (resumable) and open it.

    An existing complete folder of the same settings is returned as it is; one of other settings is
    replaced only with ``overwrite``."""
    from tqdm import tqdm

    out = Path(out)
    if (out / MANIFEST).is_file():
        existing = GroundingFrames(out)
        if existing.config == cfg.to_dict():
            return existing
        if not overwrite:
            raise FileExistsError(f"{out} holds grounding frames of other settings ({existing.config}); "
                                  "pass --overwrite to replace them")
    elif out.exists() and any(out.iterdir()):
        raise FileExistsError(f"{out} exists and does not hold grounding frames; choose another folder")
    partial = out.parent / (out.name + ".partial")
    _prepare_partial(partial, cfg)
    pending = [s for s in range(cfg.n_shards) if not _shard_path(partial, s).is_file()]
    bar = tqdm(total=cfg.frames, initial=cfg.frames - sum(cfg.shard_frames(s) for s in pending),
               desc="grounding frames", unit="frame", disable=not progress)
    jobs = [(cfg.to_dict(), s, str(partial)) for s in pending]
    if cfg.workers == 1 or len(jobs) <= 1:
        for job in jobs:
            bar.update(cfg.shard_frames(_work(job)))
    else:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(min(cfg.workers, len(jobs)), initializer=_init_worker) as pool:
            for shard in pool.imap_unordered(_work, jobs):
                bar.update(cfg.shard_frames(shard))
    bar.close()
    _merge(cfg, partial, out)
    shutil.rmtree(partial)
    return GroundingFrames(out)


def _merge(cfg: GroundingFramesConfig, partial: Path, out: Path) -> None:
    """The shards of ``partial`` -> one array per key in ``out`` (installed complete, with its manifest)."""
    from numpy.lib.format import open_memmap

    with writing_folder(out) as tmp:
        first = np.load(_shard_path(partial, 0))
        arrays = {k: open_memmap(tmp / f"{k}.npy", mode="w+", dtype=first[k].dtype,
                                 shape=(cfg.frames, *first[k].shape[1:])) for k in first.files}
        row = 0
        for s in range(cfg.n_shards):
            shard = np.load(_shard_path(partial, s))
            n = cfg.shard_frames(s)
            for k, arr in arrays.items():
                if shard[k].shape[0] != n:
                    raise ValueError(f"{_shard_path(partial, s)}: {k} has {shard[k].shape[0]} rows, expected {n}")
                arr[row:row + n] = shard[k]
            row += n
        for arr in arrays.values():
            arr.flush()
        del arrays
        atomic_write_json(tmp / MANIFEST, {
            "format": FRAMES_FORMAT, "version": FRAMES_VERSION, "n_frames": cfg.frames, "objects": list(OBJECTS),
            "cameras": list(CAMERAS), "sizes": {cam: list(size) for cam, size in cfg.sizes.items()},
            "scenes": [get_scene(s).name for s in cfg.scenes], "config": cfg.to_dict()})
