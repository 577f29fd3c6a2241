"""The quickstart's budget: rates measured on a 2-core CPU that turn minutes into demonstrations, training steps
and chains (:func:`plan`), estimate each phase's time (:func:`estimate_seconds`), and size the training again
from the phases already timed (:func:`replan`)."""

from __future__ import annotations

from typing import Any, Sequence

from robobert.config import require
from robobert.quickstart.config import QuickstartConfig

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
INSTRUCTION_CONTRAST_STEP_FACTOR = 1.07  # a step with the instruction contrast over 32 sentences beside it, relative to
                                # one without (benchmarks/grounding_cost.py --contrast 32: +16 ms on a 0.355 s tiny step;
                                # the quickstart's step, one frame and the narrow UNet, is about 0.23 s)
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
SHARE_COLLECT = 0.172
SHARE_TRAIN = 0.5625
SHARE_EVALUATE = 0.172          # 100 chains at SECONDS_PER_CHAIN on 2 workers
UNET_STEP_SHARE = 0.26          # the UNet's share of the quickstart's step at tiny's widths (64, 128, 256;
                                # benchmarks/train_profile.py --static-size 96 --obs-steps 1: 98 of 378 ms); its
                                # convolutions' work grows with the square of the widths: 0.805 of the step at 32, 64,
                                # 128 (benchmarks/stage_step_cost.py, stage 2: 295 / 368 ms = 0.80)
STAGE1_FROZEN_STEP_FACTOR = 0.90  # a stage-1 step with a grounding-pretrained CNN's leading blocks frozen, relative to
                                # a stage-2 step (benchmarks/stage_step_cost.py --threads 2, UNet 32, 64, 128: 266 / 295 ms)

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
    step = seconds_per_train_step(cfg.grounding_weight, cfg.grounding_frames_per_batch if cfg.grounding_frames else 0,
                                  cfg.obs_steps, cfg.unet_widths)
    return step * (INSTRUCTION_CONTRAST_STEP_FACTOR if cfg.instruction_contrast > 0 else 1.0)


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

