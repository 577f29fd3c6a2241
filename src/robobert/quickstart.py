"""``robobert quickstart``: the whole pipeline on the built-in play table, end to end on a CPU.

Five phases, each resumable, each recorded in ``OUT/phases.json`` once finished:

1. ``collect``   scripted-expert demonstrations in scenes A, B, C (CALVIN's on-disk format);
2. ``convert``   into the fast store;
3. ``train``     the ``tiny`` preset through both stages (standard language with the vision encoder
                 frozen but for its last block, then the standard and natural sentences with
                 everything unfrozen), with the paper's augmentations; its CNN, language connector
                 and grounding readout start from the shipped ``playtable`` weights
                 (``pretrained_grounding``; robobert/assets/README.md);
4. ``evaluate``  CALVIN's long-horizon protocol in the unseen scene D with the held-out evaluation
                 sentences, plus a rollout video of the first chain;
5. ``report``    the results table in the terminal and ``OUT/results.md``, the success charts by chain
                 length and by task, the loss curves and the first chain's video beside them.

Re-running the same command skips finished phases and resumes an interrupted one (each phase's own
resume: finished demonstrations, store chunks, training checkpoints and evaluated chains are kept).
``--budget`` (minutes) scales demonstrations, training steps and chains through :func:`plan`, whose
rates were measured on a 2-core CPU (see the README).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence

from robobert.config import Config, ConfigError, int_list, require
from robobert.files import RUN_CONFIG, atomic_write_json, copy_folder
from robobert.policy.configuration import GROUNDING_CONDITIONS, GROUNDING_TARGETS, GroundingCondition, GroundingTarget
from robobert.sim.scenes import MAX_JITTER

PHASES = ("collect", "convert", "train", "evaluate", "report")
QUICKSTART_CONFIG = "quickstart_config.json"
PHASES_FILE = "phases.json"

# Rates of the reference machine (2 CPU cores, torch 2.13 CPU, nothing else running): they turn a time
# budget into work sizes and estimate the time left. On another machine (or this one when busy) they are
# scaled by its ``speed``: the tiny training step measured there (robobert.train.speed) over
# REFERENCE_STEP_SECONDS. Derived from the phase times of the default quickstart of 2026-12-17 (revision
# 92236c0, README), divided by the speed it measured (1.436).
REFERENCE_STEP_SECONDS = 0.44  # robobert.train.speed.measure_step_seconds() on the reference machine
SECONDS_PER_TASK_DEMO = 0.82    # one scripted subtask recorded (about 70 steps, cameras 96 + 84), per worker
JITTERED_DEMO_FACTOR = 1.24     # the same in moved and traded fixture layouts (--fixture-jitter 0.15 --fixture-swap
                                # 0.5 --lights-apart), the fixtures kept within the expert's reach (scenes.within_reach):
                                # the default plan recorded in 493 s against 397 s in the scenes' own layouts, none
                                # given up (715 s, 16 of 495 units given up, before the reach limits)
SECONDS_PER_CONVERTED_FRAME = 0.0020  # one frame into the store (cameras 96 + 84)
FRAMES_PER_TASK_DEMO = 69       # frames one recorded subtask adds (measured mean)
SECONDS_PER_TRAIN_STEP = 0.60   # one optimizer step of the tiny preset at batch 32 (96 + 84), augmentations
                                # on, checkpoints and validation included: 2454 steps in 2155 s at speed 1.436
                                # (two observation frames per sample)
OBS_FRAME_SHARE = 0.27          # the share of that step that each observation frame costs (its images through
                                # the vision encoder, FiLM and fusion), the rest being the action head, the
                                # optimizer, the data and the checkpoints: the default quickstart's training, on the
                                # same demonstrations, took 1726 s for 3659 steps at To = 1 and 1558 s for 2404 at
                                # To = 2 (benchmarks/train_profile.py --static-size 96, the step alone: 0.34)
GROUNDING_STEP_FACTOR = 1.02   # a step with the grounding loss beside the action loss, relative to one without
                                # (benchmarks/grounding_cost.py, alternating on one batch: 12.40 / 12.17 s)
SECONDS_PER_GROUNDING_FRAME = 0.020  # one labelled still frame rendered (robobert grounding-frames), per worker
GROUNDING_FRAMES_STEP_FACTOR = 1.27  # a step with 16 grounding frames beside the batch, relative to one without them
                                    # (benchmarks/grounding_cost.py --threads 2 --frames 16 on an idle host: 0.959 /
                                    # 0.754 s; the default quickstart's steps took 1.29 x the bare step's rate)
GROUNDING_ONLY_STEP_FACTOR = 0.72  # a grounding-only step (the pre-stage's: no action head), relative to a step with the
                                   # grounding loss beside the action loss, with the same 16 frames beside both
                                   # (benchmarks/grounding_cost.py --frames 16 --only --threads 1: 1.180 / 1.631 s)
SECONDS_PER_CHAIN = 8.2         # one evaluation chain of 360 steps per subtask, per worker, at an average length of
                                # about 1 (the four default quickstarts of 2026-12-24 took 1.30-1.38 times the 6.1 s
                                # measured at 0.21, relative to their recording's speed); longer chains take longer
# Shares of the budget each phase gets; converting takes what the demonstrations need. The default budget
# records 5 demonstrations per task and scene (in moved fixtures, which take JITTERED_DEMO_FACTOR longer) and
# evaluates 100 chains; training gets what keeps the whole run's estimate at 40 minutes at the reference speed
# (on a slower machine it gets less: :func:`plan`, and again when training starts: :func:`replan`).
MIN_TRAIN_FRACTION = 0.25       # a slow machine keeps at least this much of the training share's steps
DEFAULT_BUDGET_MINUTES = 40.0
SHARE_COLLECT = 0.172
SHARE_TRAIN = 0.5625
SHARE_EVALUATE = 0.172          # 100 chains at SECONDS_PER_CHAIN on 2 workers
DEFAULT_GROUNDING_WEIGHT = 0.2  # the object-grounding loss beside the action loss (docs/results/2026-12-17-grounding.md)
# Moved and traded fixtures with the readout's target and gripper positions given to the action head, at the
# plan's steps: 0.43 in D against 0.26 with the positions alone and 0.24 for the plain objective
# (docs/results/2026-12-23-quickstart-both-ends.md); 0.31 once the moved fixtures were kept within the
# expert's reach, one training each (docs/results/2026-12-23-reachable-layouts.md). Grounding frames and a
# pre-stage cost the action head steps that this budget does not have (0.18 in D with every lever:
# 2026-12-22-quickstart-grounding-recipe.md).
DEFAULT_FIXTURE_SWAP = 0.5      # probability that a demonstration trades the button and the switch
DEFAULT_FIXTURE_JITTER = 0.15   # metres the drawer, button and switch move by in each demonstration
DEFAULT_RANDOM_LOOKS = 0.5      # share of the demonstrations recorded in a random table and fixture look: 0.56 in D
                                # against 0.26 and 0.24 in the scenes' own looks, at the same steps
                                # (docs/results/2026-12-24-random-looks.md)
DEFAULT_OBS_STEPS = 1          # observation frames per sample and per prediction (To): a step takes 0.73 of a
                                # two-frame one; at the plan's 2951 steps 0.88 in A (two frames: 0.42 and 0.68 over
                                # two seeds) and 0.26 in D (0.31 and 0.38), in 40 minutes
                                # (docs/results/2026-12-23-one-observation-frame.md)
DEFAULT_GROUNDING_FRAMES = 0    # labelled still frames in random layouts and looks (10,000: about 85 s on 2 workers)
DEFAULT_MIXUP = False           # robotic mixup (the paper's) blends two samples per batch: without it 0.63, 0.59 and 0.58
                                # in D and 0.75, 0.75 and 1.00 in A over three trainings, with it 0.56 and 0.53, 0.57
                                # and 0.55 (docs/results/2026-12-24-mixup-and-noise-draws.md)
LEARNING_RATE = 6e-4            # peak of both stages: at the plan's 2951 steps 0.73, 0.66 and 0.64 in D over three
                                # trainings, against 0.59 and 0.58 at 3e-4 (1e-3: 0.72 and 0.51, 2e-3: 0.39)
                                # (docs/results/2026-12-24-learning-rate.md)
DEFAULT_PRETRAINED_GROUNDING = "playtable"  # the connector, CNN and readout start from a grounding-only training
                                # shipped with the package (robobert/assets/README.md); "none": from scratch
DEFAULT_UNET_WIDTHS = (32, 64, 128)  # the action head's UNet (tiny's: 64, 128, 256): on the demonstrations and in the
                                # training time of the last default run, 1.10 and 1.02 in D over two trainings against
                                # 1.15 and 0.89 (docs/results/2026-12-24-frozen-stage1.md)
UNET_STEP_SHARE = 0.26          # the UNet's share of the quickstart's step at tiny's widths (64, 128, 256;
                                # benchmarks/train_profile.py --static-size 96 --obs-steps 1: 98 of 378 ms); its
                                # convolutions' work grows with the square of the widths: 0.805 of the step at 32, 64,
                                # 128 (benchmarks/stage_step_cost.py, stage 2: 295 / 368 ms = 0.80)
STAGE1_FROZEN_STEP_FACTOR = 0.90  # a stage-1 step with a grounding-pretrained CNN's leading blocks frozen, relative to
                                # a stage-2 step (benchmarks/stage_step_cost.py --threads 2, UNet 32, 64, 128: 266 / 295 ms)


@dataclasses.dataclass
class QuickstartConfig(Config):
    """What the quickstart runs; written to ``OUT/quickstart_config.json`` and checked on resume.

    Derived from a time budget by :func:`plan`; every field can be overridden from the command line.
    """

    LEGACY_FIELDS = {"chain": "follow_up_tasks"}  # saved before follow_up_tasks had its name
    # saved before these fields existed: those runs trained on two frames, on demonstrations in the scenes' own looks,
    # with robotic mixup, at a peak learning rate of 3e-4, with a CNN learnt from scratch
    LEGACY_DEFAULTS = {"obs_steps": 2, "random_looks": 0.0, "mixup": True, "lr": 3e-4,
                       "pretrained_grounding": "none", "unet_widths": [64, 128, 256], "replan": False}

    out: str = "runs/quickstart"
    budget_minutes: float = DEFAULT_BUDGET_MINUTES
    train_scenes: list[str] = dataclasses.field(default_factory=lambda: ["A", "B", "C"])
    eval_scene: str = "D"
    tasks: str = "all"
    episodes_per_task: int = 3
    follow_up_tasks: int = 1
    """Extra recorded tasks chained after each demonstration's task (``CollectConfig.follow_up_tasks``)."""
    steps_stage1: int = 2000
    steps_stage2: int = 1000
    batch_size: int = 32
    lr: float = LEARNING_RATE
    """Peak learning rate of both stages (AdamW, after ``min(100, steps // 10)`` warm-up steps, cosine to 0)."""
    obs_steps: int = DEFAULT_OBS_STEPS
    """Observation frames per sample (the policy's ``n_obs_steps``, To; the paper takes "the last 1-2 frames")."""
    augment: bool = True
    mixup: bool = DEFAULT_MIXUP
    """Robotic mixup among the augmentations (``AugmentConfig.mixup``; the paper's, off here: the quickstart's
    underfit ``tiny`` does better without it); only with ``augment``."""
    mirror: float = 0.0
    """Probability of the mirror augmentation (``robobert.data.mirror``; not in the paper); 0: off."""
    fixture_jitter: float = DEFAULT_FIXTURE_JITTER
    """Metres each demonstration moves the drawer, button and switch by (``robobert.sim.scenes.random_layout``;
    not in CALVIN); 0: the scenes' own layouts."""
    fixture_swap: float = DEFAULT_FIXTURE_SWAP
    """Probability that a demonstration's button and switch trade places (not in CALVIN); 0: never."""
    fixture_lights_apart: bool = True
    """The LED and the lightbulb move on their own rather than with their button and switch, in the jittered
    demonstrations and in the grounding frames (``random_layout(lights_apart=True)``; not in CALVIN)."""
    random_looks: float = DEFAULT_RANDOM_LOOKS
    """Probability that a demonstration is recorded with a random table texture or tint and fixture colour
    (``robobert.sim.looks.paint``; not in CALVIN); 0: each scene's own look."""
    grounding_weight: float = DEFAULT_GROUNDING_WEIGHT
    """Weight of the object-grounding loss beside the action loss in both stages (``robobert.policy.grounding``,
    not in the paper); 0: off."""
    grounding_frames: int = DEFAULT_GROUNDING_FRAMES
    """Labelled still frames in random fixture layouts rendered after the demonstrations
    (``robobert.sim.grounding_frames``, not in the paper or CALVIN) for the grounding loss; 0: none."""
    grounding_frames_per_batch: int = 16
    """Grounding frames drawn beside every training batch (``train.grounding_frames``) when there are any."""
    grounding_condition: GroundingCondition = "target+gripper"
    """What the action head is given of the grounding readout (``GroundingConfig.condition``): "none",
    "target" (where the instruction's object is), "target+gripper" (it and where the hand is) or "all"."""
    grounding_target: GroundingTarget = "named"
    """How the readout finds the instruction's object (``GroundingConfig.target``): "map" or "named"."""
    pretrained_grounding: str = DEFAULT_PRETRAINED_GROUNDING
    """What the policy's language connector, CNN and grounding readout start from (``GroundingConfig.pretrained``):
    a shipped name ("playtable"), a file of ``robobert export-grounding``, or "none" (learnt from scratch)."""
    unet_widths: list[int] = dataclasses.field(default_factory=lambda: list(DEFAULT_UNET_WIDTHS))
    """The action head's UNet channel widths, one per level (``UnetConfig.down_dims``; tiny's: 64, 128, 256)."""
    grounding_only_steps: int = 0
    """Steps before stage 1 that train the grounding loss alone (a pre-stage: stage 1 runs ``steps_stage1``
    more with ``train.grounding_only_steps`` of them first); their time comes out of training's share."""
    chains: int = 20
    max_steps: int = 360
    speed: float = 1.0
    """This machine's tiny training step over the reference machine's (``REFERENCE_STEP_SECONDS``), measured
    when the plan was made; every rate of the plan is multiplied by it. 1: as fast."""
    replan: bool = True
    """When training starts, size the planned training steps again for the speed the recording and the
    conversion ran at (:func:`replan`; ``speed``, a 10 s probe, is the first guess): steps given explicitly, and
    phases resumed from an interruption, leave them as they are. The steps trained are in ``OUT/phases.json``
    and ``OUT/results.json``."""
    workers: int = 2
    video_chains: int = 1
    seed: int = 0
    # cameras rendered at the sizes the tiny preset consumes (it would resize CALVIN's 200x200 to 96x96):
    # collection, augmentation, loading and evaluation then move 4x fewer pixels
    static_size: int = 96
    gripper_size: int = 84

    def validate(self) -> None:
        require(self.budget_minutes > 0, f"budget must be positive, got {self.budget_minutes}")
        require(len(self.train_scenes) >= 1, "at least one training scene")
        require(self.eval_scene not in self.train_scenes or len(self.train_scenes) == 4,
                "the evaluation scene should be unseen in training (ABC -> D); pass all four scenes for ABCD -> D")
        require(self.episodes_per_task >= 1, "episodes_per_task must be >= 1")
        require(self.follow_up_tasks >= 0, "follow_up_tasks must be >= 0")
        require(self.steps_stage1 >= 1 and self.steps_stage2 >= 1, "training steps must be >= 1")
        require(self.batch_size >= 1, "batch_size must be >= 1")
        require(0.0 < self.lr < 1.0, f"lr must be in (0, 1), got {self.lr}")
        from robobert.policy.configuration import make_preset

        tiny = make_preset("tiny")  # its own rule, n_obs_steps - 1 + n_action_steps <= horizon, checked before recording
        most = tiny.horizon - tiny.n_action_steps + 1
        require(1 <= self.obs_steps <= most, f"obs_steps must be between 1 and {most} (the tiny preset executes "
                                             f"{tiny.n_action_steps} of {tiny.horizon} actions), got {self.obs_steps}")
        require(0.0 <= self.mirror <= 1.0, f"mirror is a probability in [0, 1], got {self.mirror}")
        require(0.0 <= self.fixture_jitter <= MAX_JITTER,
                f"fixture_jitter must be between 0 and {MAX_JITTER} m, got {self.fixture_jitter}")
        require(0.0 <= self.fixture_swap <= 1.0, f"fixture_swap is a probability in [0, 1], got {self.fixture_swap}")
        require(0.0 <= self.random_looks <= 1.0, f"random_looks is a probability in [0, 1], got {self.random_looks}")
        require(not self.fixture_lights_apart or self.fixture_jitter > 0 or self.grounding_frames > 0,
                "fixture_lights_apart moves the lights of jittered demonstrations or of grounding frames: it needs "
                "fixture_jitter > 0 or grounding_frames > 0")
        require(self.grounding_weight >= 0.0, f"grounding_weight must be >= 0, got {self.grounding_weight}")
        require(self.grounding_frames >= 0, f"grounding_frames must be >= 0, got {self.grounding_frames}")
        require(self.grounding_frames_per_batch >= 1,
                f"grounding_frames_per_batch must be >= 1, got {self.grounding_frames_per_batch}")
        require(self.grounding_frames == 0 or self.grounding_weight > 0,
                "grounding_frames need a grounding_weight > 0")
        require(self.grounding_condition in GROUNDING_CONDITIONS,
                f"grounding_condition must be one of {', '.join(GROUNDING_CONDITIONS)}, "
                f"got {self.grounding_condition!r}")
        require(self.grounding_target in GROUNDING_TARGETS,
                f"grounding_target must be map or named, got {self.grounding_target!r}")
        require(bool(self.pretrained_grounding.strip()),
                "pretrained_grounding must name shipped weights, a file, or 'none'")
        require(self.pretrained_grounding == "none" or self.grounding_weight > 0 or self.grounding_condition != "none",
                "pretrained_grounding loads a grounding readout that neither trains (grounding_weight 0) nor "
                "conditions the action head (grounding_condition none): pass --pretrained-grounding none")
        try:  # the policy config's own rules for the widths (the group norms, the horizon's down-sampling)
            tiny.replace(unet=tiny.unet.replace(down_dims=tuple(self.unet_widths)))
        except ConfigError as e:
            raise ConfigError(f"unet_widths {self.unet_widths}: {e}") from e
        require(self.grounding_only_steps >= 0, f"grounding_only_steps must be >= 0, got {self.grounding_only_steps}")
        require(self.grounding_only_steps == 0 or self.grounding_weight > 0,
                "grounding_only_steps need a grounding_weight > 0")
        require(self.chains >= 1, "chains must be >= 1")
        require(self.max_steps >= 1, "max_steps must be >= 1")
        require(0.0 < self.speed < 100.0, f"speed is a ratio of step times in (0, 100), got {self.speed}")
        require(self.workers >= 1, "workers must be >= 1")
        require(self.video_chains >= 0, "video_chains must be >= 0")
        require(16 <= self.static_size <= 400 and 16 <= self.gripper_size <= 400,
                f"camera sizes must be in [16, 400], got {self.static_size} and {self.gripper_size}")

    @property
    def camera_sizes(self) -> dict[str, tuple[int, int]]:
        """``{"static_size": (H, W), "gripper_size": (H, W)}``, as recording and evaluation both take them."""
        return {"static_size": (self.static_size, self.static_size),
                "gripper_size": (self.gripper_size, self.gripper_size)}


def policy_config(cfg: QuickstartConfig):
    """The policy the quickstart trains (a :class:`robobert.policy.PolicyConfig`): ``tiny`` with ``cfg``'s
    observation frames, grounding condition and target, pretrained perception and UNet widths."""
    from robobert.policy import make_preset
    from robobert.policy.pretrained_grounding import from_option

    policy = make_preset("tiny", n_obs_steps=cfg.obs_steps)
    return policy.replace(grounding=policy.grounding.replace(
        condition=cfg.grounding_condition, target=cfg.grounding_target,
        pretrained=from_option(cfg.pretrained_grounding)), unet=policy.unet.replace(down_dims=tuple(cfg.unet_widths)))


def seconds_per_train_step(grounding_weight: float, frames_per_batch: int = 0, obs_steps: int = 2,
                           unet_widths: Sequence[int] = (64, 128, 256)) -> float:
    """One optimizer step at batch 32 under the measured rates, with the grounding loss when its weight > 0 and
    ``frames_per_batch`` grounding frames beside it (their cost taken as proportional to their number), for
    samples of ``obs_steps`` observation frames (each costs ``OBS_FRAME_SHARE`` of the two-frame step), with an
    action head of ``unet_widths`` (``UNET_STEP_SHARE`` of the step at tiny's, scaled by the widths squared)."""
    base = SECONDS_PER_TRAIN_STEP * (1.0 + (obs_steps - 2) * OBS_FRAME_SHARE)
    base *= 1.0 - UNET_STEP_SHARE + UNET_STEP_SHARE * (unet_widths[0] / 64) ** 2
    if grounding_weight <= 0:
        return base
    return base * (GROUNDING_STEP_FACTOR + (GROUNDING_FRAMES_STEP_FACTOR - 1.0) * frames_per_batch / 16)


def _step_seconds(cfg: QuickstartConfig) -> float:
    return seconds_per_train_step(cfg.grounding_weight, cfg.grounding_frames_per_batch if cfg.grounding_frames else 0,
                                  cfg.obs_steps, cfg.unet_widths)


def _stage1_factor(cfg: QuickstartConfig) -> float:
    """A stage-1 step over a stage-2 step: cheaper when a grounding-pretrained CNN keeps its leading blocks frozen."""
    return STAGE1_FROZEN_STEP_FACTOR if cfg.pretrained_grounding != "none" else 1.0


def _train_reference_seconds(cfg: QuickstartConfig) -> float:
    """The training phase at the reference speed: both stages' steps and the grounding-only pre-stage."""
    steps = (cfg.steps_stage1 * _stage1_factor(cfg) + cfg.steps_stage2
             + cfg.grounding_only_steps * GROUNDING_ONLY_STEP_FACTOR)
    return steps * _step_seconds(cfg) * cfg.batch_size / 32


def plan(budget_minutes: float, workers: int = 2, n_tasks: int | None = None, speed: float = 1.0,
         **overrides: Any) -> QuickstartConfig:
    """Turn a time budget into work sizes: ``SHARE_COLLECT`` of it collecting, ``SHARE_TRAIN`` training and
    ``SHARE_EVALUATE`` evaluating (converting the demonstrations adds about 4%); rendering grounding frames
    and the grounding-only pre-stage (``grounding_only_steps``) come out of training's share.

    The rates are the module constants (measured on 2 cores) times ``speed`` (this machine's step time
    over the reference's, :func:`measure_speed`). The demonstrations and the evaluation chains do not depend
    on it (they are the dataset and the benchmark); the training steps absorb the difference, so that the
    whole run takes about as long as on the reference machine (with at least ``MIN_TRAIN_FRACTION`` of
    the training share's steps). ``overrides`` win over the plan.
    """
    require(budget_minutes > 0, f"budget must be positive, got {budget_minutes}")
    require(0.0 < speed < 100.0, f"speed is a ratio of step times in (0, 100), got {speed}")
    seconds = budget_minutes * 60.0
    if n_tasks is None:
        from robobert.sim.tasks import parse_tasks

        n_tasks = len(parse_tasks(overrides.get("tasks") or "all"))
    n_scenes = len(overrides.get("train_scenes", ["A", "B", "C"]))
    follow_ups = overrides.get("follow_up_tasks", 1)
    demos = seconds * SHARE_COLLECT * workers / (SECONDS_PER_TASK_DEMO * (1 + follow_ups))
    episodes = max(1, int(demos / (n_tasks * n_scenes)))
    chains = max(1, int(seconds * SHARE_EVALUATE * workers / SECONDS_PER_CHAIN))
    fields = dict(budget_minutes=float(budget_minutes), episodes_per_task=episodes, chains=chains, workers=workers,
                  speed=float(speed))
    fields.update({k: v for k, v in overrides.items() if k not in ("steps_stage1", "steps_stage2")})
    steps_stage1, steps_stage2 = planned_steps(QuickstartConfig(**{**fields, "steps_stage1": 1, "steps_stage2": 1}))
    fields.update(steps_stage1=steps_stage1, steps_stage2=steps_stage2)
    fields.update({k: v for k, v in overrides.items() if k in ("steps_stage1", "steps_stage2")})
    return QuickstartConfig(**fields)


def planned_steps(cfg: QuickstartConfig, speed: float | None = None) -> tuple[int, int]:
    """The training steps (stage 1, stage 2) that :func:`plan` gives ``cfg``'s budget, data and chains at ``speed``
    (default ``cfg.speed``): training's share of the budget less what the other phases take here beyond the
    reference machine's time, less rendering grounding frames and the pre-stage; two thirds in stage 1."""
    speed = cfg.speed if speed is None else speed
    seconds = cfg.budget_minutes * 60.0
    others = estimate_seconds(cfg.replace(speed=1.0))
    extra = (speed - 1.0) * sum(v for k, v in others.items() if k != "train")
    step_s = _step_seconds(cfg) * speed
    # rendering the frames comes out of training's share (at the reference speed: ``extra`` holds the rest)
    render = cfg.grounding_frames * SECONDS_PER_GROUNDING_FRAME / cfg.workers
    pre_stage = cfg.grounding_only_steps * GROUNDING_ONLY_STEP_FACTOR * step_s
    train_s = max(MIN_TRAIN_FRACTION * seconds * SHARE_TRAIN, seconds * SHARE_TRAIN - extra - render - pre_stage)
    steps = max(20, int(train_s / (step_s * (2 / 3 * _stage1_factor(cfg) + 1 / 3))))  # two thirds in stage 1
    return max(10, int(steps * 2 / 3)), max(10, steps - int(steps * 2 / 3))


def measured_speed(cfg: QuickstartConfig, done: dict[str, dict[str, Any]]) -> float | None:
    """The speed the finished ``collect`` and ``convert`` phases ran at (``done``: ``OUT/phases.json``): their wall
    time over their estimate at the reference speed. None when either has not finished or was resumed (its
    seconds then cover only its last part).

    On the four default quickstarts of 2026-12-24 that reading came within 0.90-1.08 of the training's own
    (the 10 s probe of ``speed`` read 1.37 where all three phases ran at 1.04)."""
    if any(p not in done or done[p].get("resumed", True) for p in ("collect", "convert")):
        return None
    reference = estimate_seconds(cfg.replace(speed=1.0))
    speed = (done["collect"]["seconds"] + done["convert"]["seconds"]) / (reference["collect"] + reference["convert"])
    return min(max(speed, 0.01), 99.0)


def replan(cfg: QuickstartConfig, done: dict[str, dict[str, Any]]) -> QuickstartConfig:
    """``cfg`` with its planned training steps sized again for :func:`measured_speed` (and ``speed`` set to it);
    ``cfg`` itself when it does not ``replan``, when the speed cannot be measured, or for the stages whose steps
    were not the plan's (given explicitly)."""
    speed = measured_speed(cfg, done) if cfg.replan else None
    if speed is None:
        return cfg
    speed = round(speed, 3)
    before, after = planned_steps(cfg), planned_steps(cfg, speed)
    given = (cfg.steps_stage1, cfg.steps_stage2)
    steps = [a if g == b else g for g, b, a in zip(given, before, after)]
    return cfg.replace(speed=speed, steps_stage1=steps[0], steps_stage2=steps[1])


def measure_speed(threads: int | None = None) -> float:
    """This machine's ``speed`` for :func:`plan`: the tiny preset's training step measured now
    (:func:`robobert.train.speed.measure_step_seconds`, about 10 s) over ``REFERENCE_STEP_SECONDS``."""
    from robobert.train.speed import measure_step_seconds

    return measure_step_seconds(threads=threads) / REFERENCE_STEP_SECONDS


def estimate_seconds(cfg: QuickstartConfig) -> dict[str, float]:
    """Expected wall time of each phase under the measured rates, scaled by ``cfg.speed``."""
    from robobert.sim.tasks import TASKS, parse_tasks

    n_tasks = len(TASKS) if cfg.tasks == "all" else len(parse_tasks(cfg.tasks))
    demos = n_tasks * len(cfg.train_scenes) * cfg.episodes_per_task
    reference = {
        "collect": (demos * SECONDS_PER_TASK_DEMO * (1 + cfg.follow_up_tasks)
                    * (JITTERED_DEMO_FACTOR if cfg.fixture_jitter > 0 else 1.0)
                    + cfg.grounding_frames * SECONDS_PER_GROUNDING_FRAME) / cfg.workers,
        "convert": max(5.0, demos * (1 + cfg.follow_up_tasks) * FRAMES_PER_TASK_DEMO * SECONDS_PER_CONVERTED_FRAME),
        "train": _train_reference_seconds(cfg),
        "evaluate": cfg.chains * SECONDS_PER_CHAIN * cfg.max_steps / 360 / cfg.workers,
        "report": 1.0,
    }
    return {k: v * cfg.speed for k, v in reference.items()}


class Phases:
    """The record of finished phases (``OUT/phases.json``): name -> {"seconds": wall time, ...}."""

    def __init__(self, out: Path):
        self.path = out / PHASES_FILE
        self.done: dict[str, dict[str, Any]] = json.loads(self.path.read_text()) if self.path.is_file() else {}

    def finish(self, name: str, seconds: float, **extra: Any) -> None:
        self.done[name] = {"seconds": round(seconds, 1), **extra}
        atomic_write_json(self.path, self.done)


def _fmt(seconds: float) -> str:
    seconds = int(max(0, seconds))
    return f"{seconds // 60}m{seconds % 60:02d}s"


GROUNDING_FRAMES = "grounding_frames"  # the rendered grounding frames, beside the data folder and the store


def _paths(out: Path) -> dict[str, Path]:
    return {"data": out / "data", "store": out / "store", "run": out / "train", "eval": out / "eval",
            "policy": out / "policy"}


def run_quickstart(cfg: QuickstartConfig, progress: bool = True, log: Callable[[str], None] = print,
                   threads: int | None = None) -> dict[str, Any]:
    """Run (or resume) every phase into ``cfg.out``; returns ``OUT/results.json`` (summary, meta, quickstart).

    ``threads``: torch CPU threads of training, and of each evaluation worker (None: chosen from the
    free cores, :mod:`robobert.runtime.threads`; printed)."""
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    saved = out / QUICKSTART_CONFIG
    if saved.is_file():
        previous = QuickstartConfig.load(saved)
        if previous.to_dict() != cfg.to_dict():
            diff = {k: (v, cfg.to_dict()[k]) for k, v in previous.to_dict().items() if cfg.to_dict()[k] != v}
            raise ConfigError(f"{out} holds a quickstart with other settings {diff} (saved, given); "
                              f"re-run with the same options to resume, or pass another --out")
    cfg.save(saved)
    phases = Phases(out)
    paths = _paths(out)
    estimates = estimate_seconds(cfg)
    trained = cfg  # the training's own steps and speed: :func:`replan` once recording and conversion are done

    def train_phase() -> dict[str, Any]:
        policy_dir = train_policy(trained, paths["store"], paths["run"], paths["policy"], progress=progress,
                                  threads=threads)[0]
        return {"policy": policy_dir.name, "steps": [trained.steps_stage1, trained.steps_stage2],
                "speed": trained.speed}

    steps: dict[str, Callable[[], dict[str, Any]]] = {
        "collect": lambda: _collect(cfg, paths["data"], progress),
        "convert": lambda: _convert(paths["data"], paths["store"], progress),
        "train": train_phase,
        "evaluate": lambda: {"avg_len": evaluate_policy(cfg, paths["policy"], paths["eval"], progress,
                                                        threads=threads)["avg_len"]},
        "report": lambda: _report(cfg, out, paths, phases, log),
    }
    for i, name in enumerate(PHASES, 1):
        if name == "train" and name not in phases.done and not (paths["run"] / RUN_CONFIG).is_file():
            trained = replan(cfg, phases.done)
            if trained is not cfg:
                log(f"[robobert] recording and conversion ran at {trained.speed:.2f} x the reference machine's time "
                    f"(the probe guessed {cfg.speed:.2f}): training takes {trained.steps_stage1} + "
                    f"{trained.steps_stage2} steps (planned: {cfg.steps_stage1} + {cfg.steps_stage2})")
                estimates = estimate_seconds(trained)
        left = sum(estimates[p] for p in PHASES[i - 1:] if p not in phases.done)
        if name in phases.done and name != "report":
            log(f"[{i}/{len(PHASES)}] {name}: done earlier ({_fmt(phases.done[name]['seconds'])}), skipped")
            continue
        log(f"[{i}/{len(PHASES)}] {name}: about {_fmt(estimates[name])} (all phases left: about {_fmt(left)})")
        t0 = time.perf_counter()
        extra = steps[name]()
        phases.finish(name, time.perf_counter() - t0, **(extra or {}))
    return json.loads((out / "results.json").read_text())


def _collect(cfg: QuickstartConfig, data: Path, progress: bool) -> dict[str, Any]:
    from robobert.sim.recorder import CollectConfig, collect
    from robobert.sim.tasks import parse_tasks

    ccfg = CollectConfig(out=str(data), split="training", scenes=list(cfg.train_scenes),
                         tasks=parse_tasks(cfg.tasks), episodes_per_task=cfg.episodes_per_task,
                         follow_up_tasks=cfg.follow_up_tasks,
                         workers=cfg.workers, seed=cfg.seed, fixture_jitter=cfg.fixture_jitter,
                         fixture_swap=cfg.fixture_swap, random_looks=cfg.random_looks,
                         fixture_lights_apart=cfg.fixture_lights_apart and cfg.fixture_jitter > 0, **cfg.camera_sizes)
    resumed = data.is_dir() and any(data.iterdir())  # demonstrations recorded earlier are kept, not timed
    split = collect(ccfg, progress=progress)
    done = {"frames": len(list(split.glob("episode_*.npz"))), "resumed": resumed}
    if cfg.grounding_frames:
        from robobert.sim.grounding_frames import GroundingFramesConfig, render_grounding_frames

        gcfg = GroundingFramesConfig(scenes=list(cfg.train_scenes), frames=cfg.grounding_frames, seed=cfg.seed,
                                     workers=cfg.workers, lights_apart=cfg.fixture_lights_apart,
                                     static_size=(cfg.static_size, cfg.static_size),
                                     gripper_size=(cfg.gripper_size, cfg.gripper_size))
        done["grounding_frames"] = len(render_grounding_frames(gcfg, data.parent / GROUNDING_FRAMES, progress))
    return done


def _convert(data: Path, store_dir: Path, progress: bool) -> dict[str, Any]:
    from robobert.data import Store, convert, is_store

    resumed = store_dir.exists()
    if is_store(store_dir):  # converted earlier, the phase record was not written: reuse it
        store = Store(store_dir, verify=True)
    else:  # a fresh conversion, or the resume of an interrupted one
        store = convert(data / "training", store_dir, progress=progress)
    return {"frames": store.n_frames, "annotations": len(store.annotations), "resumed": resumed}


def prepare_store(cfg: QuickstartConfig, progress: bool = True) -> Path:
    """Collect (resumable) and convert the demonstrations ``cfg`` asks for into ``OUT/store``."""
    from robobert.data import is_store

    out = Path(cfg.out)
    if not is_store(out / "store"):
        _collect(cfg, out / "data", progress)
        _convert(out / "data", out / "store", progress)
    return out / "store"


def train_policy(cfg: QuickstartConfig, store: Path, run: Path, policy_dir: Path, recipe: str = "two-stage",
                 augment: Any = None, progress: bool = True, threads: int | None = None
                 ) -> tuple[Path, dict[str, float]]:
    """Train the ``tiny`` preset on ``store`` into ``run`` (resuming it if it exists); export to ``policy_dir``.
    Returns ``policy_dir`` and the last stage's final validation metrics (e.g. ``val/action_mse``).

    ``recipe`` "two-stage" runs ``steps_stage1`` + ``steps_stage2``; "direct" one stage of their sum.
    ``augment``: an AugmentConfig (default: the paper's, translation off, plus the mirror when
    ``cfg.mirror`` > 0).
    """
    from robobert.data import AugmentConfig, DataConfig
    from robobert.train import RunConfig, align_data_with_policy, load_run_config, train

    if (run / RUN_CONFIG).is_file():
        result = train(load_run_config(run), resume=True, progress=progress, threads=threads)
    else:
        if augment is None:
            augment = AugmentConfig(mixup=cfg.mixup) if cfg.augment else AugmentConfig.none()
            if cfg.mirror > 0:
                augment = augment.replace(mirror=True, mirror_prob=cfg.mirror)
        policy = policy_config(cfg)
        frames = Path(store).parent / GROUNDING_FRAMES if cfg.grounding_frames else None  # beside the store
        if frames is not None and not frames.is_dir():
            raise ConfigError(f"grounding_frames={cfg.grounding_frames} but {frames} (beside the store) does not "
                              f"exist: render them with `robobert grounding-frames {frames} --frames "
                              f"{cfg.grounding_frames}` or pass --grounding-frames 0")
        run_cfg = RunConfig(out=str(run), recipe=recipe, policy=policy,
                            data=DataConfig(path=str(store), augment=augment,
                                            grounding_frames=None if frames is None else str(frames)))

        def stage_train(stage, steps: int, seed: int, grounding_only: int = 0):
            """The stage's training: ``grounding_only`` pre-stage steps first, then ``steps`` of both losses,
            under one learning-rate schedule."""
            return stage.train.replace(steps=grounding_only + steps, batch_size=cfg.batch_size, seed=seed,
                                       lr=cfg.lr, warmup_steps=min(100, steps // 10),
                                       checkpoint_every=max(50, (grounding_only + steps) // 10),
                                       grounding_weight=cfg.grounding_weight, grounding_only_steps=grounding_only,
                                       grounding_frames=cfg.grounding_frames_per_batch if frames is not None else 0)

        pre = cfg.grounding_only_steps
        run_cfg.stage1.train = stage_train(run_cfg.stage1, cfg.steps_stage1, cfg.seed, pre)
        run_cfg.stage2.train = stage_train(run_cfg.stage2, cfg.steps_stage2, cfg.seed + 1)
        run_cfg.direct.train = stage_train(run_cfg.direct, cfg.steps_stage1 + cfg.steps_stage2, cfg.seed, pre)
        result = train(align_data_with_policy(run_cfg), progress=progress, threads=threads)
    if not result.completed or result.policy_dir is None:
        raise RuntimeError(f"training in {run} did not complete; re-run to resume")
    copy_folder(result.policy_dir, policy_dir)
    return policy_dir, dict(result.stages[-1].metrics)


def evaluate_policy(cfg: QuickstartConfig, policy_dir: Path, eval_dir: Path, progress: bool = True,
                    threads: int | None = None) -> dict[str, Any]:
    """CALVIN's long-horizon protocol on ``cfg.chains`` chains of the play table's ``cfg.eval_scene``;
    each of the ``cfg.workers`` workers gets ``threads`` torch threads (None: its share of the free cores)."""
    from robobert.evaluate.runner import EvalConfig, evaluate
    from robobert.runtime.threads import choose_threads

    choice = choose_threads(threads, workers=cfg.workers)
    print(f"[robobert] evaluation {choice.describe()}")
    ecfg = EvalConfig(env="playtable", scene=cfg.eval_scene, chains=cfg.chains, workers=cfg.workers,
                      max_steps=cfg.max_steps, video_chains=cfg.video_chains, policy="checkpoint",
                      checkpoint=str(policy_dir), seed=cfg.seed, torch_threads=choice.threads, **cfg.camera_sizes)
    return evaluate(ecfg, eval_dir, progress=progress)


def _report(cfg: QuickstartConfig, out: Path, paths: dict[str, Path], phases: Phases,
            log: Callable[[str], None]) -> dict[str, Any]:
    from robobert.evaluate.report import markdown_table

    eval_dir = paths["eval"]
    results = json.loads((eval_dir / "results.json").read_text())
    summary = results["summary"]
    results["quickstart"] = {"config": cfg.to_dict(),
                             "phase_seconds": {k: v["seconds"] for k, v in phases.done.items()},
                             "train_steps": phases.done.get("train", {}).get("steps")}
    atomic_write_json(out / "results.json", results)
    for name in ("success_by_length.png", "success_by_task.png"):
        if (eval_dir / name).is_file():
            shutil.copy2(eval_dir / name, out / name)
    for stage in ("stage1", "stage2"):
        curve = paths["run"] / stage / "loss_curve.png"
        if curve.is_file():
            shutil.copy2(curve, out / f"loss_curve_{stage}.png")
    videos = sorted((eval_dir / "videos").glob("*")) if (eval_dir / "videos").is_dir() else []
    for v in videos[:1]:
        shutil.copy2(v, out / f"rollout{v.suffix}")
    table = markdown_table(summary, title=f"RoboBERT tiny, trained on {','.join(cfg.train_scenes)}, "
                                          f"evaluated on unseen {cfg.eval_scene} (held-out sentences)")
    timing = "\n".join(f"| {k} | {_fmt(v['seconds'])} |" for k, v in phases.done.items())
    text = f"{table}\n\n| phase | wall time |\n|---|---|\n{timing}\n"
    (out / "results.md").write_text(text)
    log("\n" + text)
    log(f"outputs in {out}: policy/, results.json, results.md, success_by_length.png, success_by_task.png, "
        f"loss curves, rollout video")
    return {}


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "quickstart",
        help="record demos, train the tiny preset through both stages, evaluate in the unseen scene D",
        description=__doc__.split("\n\n")[0] + " Re-running the same command resumes.",
    )
    p.add_argument("--out", default="runs/quickstart", help="output folder (default runs/quickstart)")
    p.add_argument("--budget", type=float, default=DEFAULT_BUDGET_MINUTES, metavar="MINUTES",
                   help="time budget in minutes on 2 CPU cores; scales demos, steps and chains (default 40)")
    p.add_argument("--workers", type=int, default=2, help="worker processes for collection and evaluation")
    for name, typ in (("episodes-per-task", int), ("steps-stage1", int), ("steps-stage2", int), ("chains", int),
                      ("max-steps", int), ("batch-size", int), ("obs-steps", int), ("video-chains", int),
                      ("seed", int), ("static-size", int), ("gripper-size", int)):
        p.add_argument(f"--{name}", type=typ, default=None, help="override the budget's plan")
    p.add_argument("--follow-up-tasks", "--chain", dest="follow_up_tasks", type=int, default=None, metavar="K",
                   help="extra recorded tasks chained after each demonstration's task (--chain: the same; "
                        "override the budget's plan)")
    p.add_argument("--lr", type=float, default=None, metavar="LR",
                   help=f"peak learning rate of both training stages (default {LEARNING_RATE:g})")
    p.add_argument("--tasks", default=None, help="'all' or comma-separated task names (default all)")
    p.add_argument("--no-augment", action="store_true", help="train without the paper's augmentations")
    p.add_argument("--mixup", action=argparse.BooleanOptionalAction, default=None,
                   help="robotic mixup among the augmentations (the paper's; --no-mixup: salt-and-pepper and colour "
                        "jitter alone; "
                        f"default {'on' if DEFAULT_MIXUP else 'off'})")
    p.add_argument("--mirror", type=float, nargs="?", const=0.5, default=None, metavar="PROB",
                   help="also train on left-right mirrored samples with probability PROB (default 0.5; not in "
                        "the paper; the play table's layouts B and D are mirrors of A and C)")
    p.add_argument("--fixture-jitter", type=float, default=None, metavar="METRES",
                   help="record each demonstration with the drawer, button and switch moved by up to this much "
                        f"in x and y (not in CALVIN; default {DEFAULT_FIXTURE_JITTER}; 0: the scenes' own places)")
    p.add_argument("--fixture-swap", type=float, default=None, metavar="PROB",
                   help="record each demonstration with the button and the switch trading places with probability "
                        f"PROB (not in CALVIN; default {DEFAULT_FIXTURE_SWAP}; 0: the scenes' own layouts)")
    p.add_argument("--lights-apart", dest="fixture_lights_apart", action=argparse.BooleanOptionalAction,
                   default=None,
                   help="move the LED and the lightbulb on their own rather than with their button and switch, in "
                        "the jittered demonstrations and the grounding frames (not in CALVIN; on by default, off "
                        "with --no-lights-apart or --fixture-jitter 0 without grounding frames)")
    p.add_argument("--random-looks", type=float, default=None, metavar="PROB",
                   help="record a demonstration with a random table texture or tint and fixture colour with probability "
                        f"PROB; what names an object keeps its colour (not in CALVIN; default {DEFAULT_RANDOM_LOOKS})")
    p.add_argument("--threads", type=int, default=None,
                   help="torch threads of training and of each evaluation worker (default: from the free cores)")
    p.add_argument("--grounding-weight", type=float, default=None, metavar="W",
                   help="train the vision encoder to locate the named objects too, with this weight beside the action "
                        f"loss (robobert.policy.grounding; not in the paper; default {DEFAULT_GROUNDING_WEIGHT}; 0: off)")
    p.add_argument("--grounding-frames", type=int, default=None, metavar="N",
                   help="render N labelled still frames in random fixture layouts after the demonstrations and train "
                        "the grounding loss on them too (robobert.sim.grounding_frames; not in the paper; default "
                        f"{DEFAULT_GROUNDING_FRAMES}; 0: none)")
    p.add_argument("--grounding-frames-per-batch", type=int, default=None, metavar="N",
                   help="grounding frames beside every training batch (default 16)")
    p.add_argument("--grounding-condition", choices=GROUNDING_CONDITIONS, default=None,
                   help="give the action head the grounding readout's positions: of the instruction's object "
                        "(target), it and the gripper's (target+gripper, the default), every named object's (all), "
                        "or none")
    p.add_argument("--grounding-target", choices=GROUNDING_TARGETS, default=None,
                   help="how the readout finds the instruction's object: its own map (map) or the named objects' "
                        "positions chosen by a classifier of the instruction (named, the default)")
    p.add_argument("--grounding-only-steps", type=int, default=None, metavar="N",
                   help="train the grounding loss alone for N steps before stage 1 (a pre-stage; needs a grounding "
                        "weight > 0; its time comes out of training's share; default 0)")
    p.add_argument("--pretrained-grounding", default=None, metavar="NAME|FILE|none",
                   help="what the language connector, the CNN and the grounding readout start from: the weights "
                        "shipped for the play table (playtable, the default; robobert/assets/README.md), a file of "
                        "`robobert export-grounding`, or none (learnt from scratch, as before 2026-12-24)")
    p.add_argument("--unet-widths", type=lambda v: list(int_list(v)), default=None, metavar="C1,C2,...",
                   help="the action head's UNet channel widths, one per level (default "
                        f"{','.join(map(str, DEFAULT_UNET_WIDTHS))}; the tiny preset's: 64,128,256)")
    p.add_argument("--speed", type=float, default=None, metavar="FACTOR",
                   help="this machine's training step time over the reference machine's, for the plan (default: "
                        "measured, about 10 s; a resumed run keeps its own; given, it also stands for --no-replan)")
    p.add_argument("--replan", action=argparse.BooleanOptionalAction, default=None,
                   help="size the training steps again when training starts, for the speed that recording and "
                        "conversion ran at (default on; --no-replan: the plan's steps)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_cli)


def config_from_args(args: argparse.Namespace) -> QuickstartConfig:
    """``--budget``'s plan with every option the command line gave (quickstart and ablate share it)."""
    overrides = {k: v for k, v in vars(args).items()
                 if k in {f.name for f in dataclasses.fields(QuickstartConfig)} and v is not None
                 and k not in ("budget_minutes", "workers", "out")}
    if getattr(args, "no_augment", False):
        overrides["augment"] = False
    if (overrides.get("fixture_jitter") == 0 and not overrides.get("grounding_frames", DEFAULT_GROUNDING_FRAMES)
            and "fixture_lights_apart" not in overrides):
        overrides["fixture_lights_apart"] = False  # nothing moves the lights then: the default does not apply
    if overrides.get("speed") is not None:  # a speed given on the command line is the plan's, not a first guess
        overrides.setdefault("replan", False)
    elif not {"steps_stage1", "steps_stage2"} <= set(overrides):
        overrides["speed"] = planned_speed(Path(args.out), getattr(args, "threads", None))
    return plan(args.budget, workers=args.workers, out=args.out, **overrides)


def planned_speed(out: Path, threads: int | None = None, log: Callable[[str], None] = print) -> float:
    """The ``speed`` the plan of ``out`` uses: a resumed quickstart's own (from its saved config), else
    :func:`measure_speed` now (printed)."""
    saved = out / QUICKSTART_CONFIG
    if saved.is_file():
        return QuickstartConfig.load(saved).speed
    speed = round(measure_speed(threads), 3)
    log(f"[robobert] a tiny training step takes {speed * REFERENCE_STEP_SECONDS:.2f} s here ({speed:.2f} x the reference machine's "
        f"{REFERENCE_STEP_SECONDS:.2f} s): the plan's training steps are sized for that until recording and "
        f"conversion are timed (--speed to set it)")
    return speed


def _cli(args: argparse.Namespace) -> int:
    try:
        require(args.threads is None or args.threads >= 1, f"--threads must be >= 1, got {args.threads}")
        cfg = config_from_args(args)
        summary = run_quickstart(cfg, progress=not args.quiet, threads=args.threads)
    except (ConfigError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"average length in scene {cfg.eval_scene}: {summary['summary']['avg_len']:.2f} of 5")
    return 0
