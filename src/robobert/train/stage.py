"""What one training stage is built from, and where it starts: the setup before its first step.

:func:`build_stage` makes, in this order, everything the loop of :mod:`robobert.train.trainer` steps:
a policy saved at ``init_from`` (first: it keeps its saved configuration), the stage's datasets (windows
cut for the policy's cameras and timing: the saved one's, or the run's), a fresh policy when none is saved,
the data's action statistics in the policy and the stage's freezing, the AdamW parameter groups and the
schedule, the batched augmenter and its generator, the EMA, and the Accelerate-prepared training step.
:func:`starting_point` then restores the newest checkpoint when resuming (parameters, optimizer,
schedule, EMA, RNG states, data position, the loss window of the log line) or clears the stage's old
checkpoints when not. The order of the random draws is part of the exact-resume contract.
"""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path
from typing import Any

import torch

from robobert.config import ConfigError
from robobert.data import Augmenter, build_datasets
from robobert.policy import RoboBERTPolicy
from robobert.policy.demonstrations import record_of_store
from robobert.policy.normalize import check_raw_action_range
from robobert.task_model import GRIPPER
from robobert.train.batches import TrainStep
from robobert.train.checkpoint import latest_checkpoint, load_checkpoint
from robobert.train.config import RunConfig, StageConfig, TrainConfig, data_for_policy
from robobert.train.ema import EMA
from robobert.train.optim import build_optimizer, build_scheduler
from robobert.train.resume import apply_rates, check_against_checkpoint, config_changes, configured_rates
from robobert.train.sampler import DataPosition


@dataclasses.dataclass
class StageSetup:
    """Everything stage ``name`` trains with, built by :func:`build_stage`."""

    name: str
    run_cfg: RunConfig
    stage: StageConfig
    tc: TrainConfig                      # the stage's TrainConfig, steps resolved for this data and world size
    folder: Path                         # the stage folder (checkpoints/, metrics.csv, policy/, DONE.json)
    accelerator: Any
    train_ds: Any
    val_ds: Any | None
    policy: Any                          # the raw (unwrapped) RoboBERTPolicy
    optimizer: Any                       # prepared by Accelerate
    scheduler: Any
    ema: EMA
    step_module: Any                     # TrainStep, prepared (DDP-wrapped over several processes)
    generators: dict[str, torch.Generator]   # saved with every checkpoint ("augment")
    rates: list[float]                   # each parameter group's base learning rate as configured
    frames: Any | None = None            # GroundingFrameSampler of train.grounding_frames (None: none)
    instructions: Any | None = None      # InstructionContrastSampler of train.instruction_contrast (None: off)

    @property
    def ckpt_root(self) -> Path:
        return self.folder / "checkpoints"

    @property
    def main(self) -> bool:
        return self.accelerator.is_main_process

    @property
    def device(self) -> torch.device:
        return self.accelerator.device

    @property
    def rank(self) -> int:
        return self.accelerator.process_index

    @property
    def world(self) -> int:
        return self.accelerator.num_processes


@dataclasses.dataclass
class StartingPoint:
    """Where a stage's loop starts: step 0 of a fresh stage, or a restored checkpoint's."""

    step: int = 0
    position: DataPosition = dataclasses.field(default_factory=DataPosition)
    window_loss: list[float] = dataclasses.field(default_factory=list)  # losses since the last log line
    checkpoint: Path | None = None       # the checkpoint restored (None: a fresh start)

    @property
    def resumed_from(self) -> int | None:
        return self.step if self.checkpoint is not None else None


def make_augmenter(cfg: Any, device: torch.device, seed: int) -> tuple[Any, torch.Generator]:
    """The data area's batched augmenter and the generator of its draws, on the training device."""
    return Augmenter(cfg), torch.Generator(device=device).manual_seed(seed)


def check_grounding(tc: Any, policy: Any, dataset: Any) -> None:
    """Refuse a grounding schedule the policy or the data cannot follow (ConfigError naming the problem):
    grounding-only steps need a grounding head and labelled data; labelled data must name the head's objects."""
    objects = tuple(getattr(dataset, "objects", ()) or ())
    head = tuple(policy.config.grounding.objects)
    if tc.grounding_only_steps and not (head and objects):
        raise ConfigError(f"train.grounding_only_steps={tc.grounding_only_steps} needs a policy with a grounding head "
                          f"(grounding.objects) and a store with object labels; "
                          f"{'the policy has no head' if not head else 'the store has no labels'}")
    if tc.grounding_weight > 0 and head and objects and objects != head:
        hint = ("; recordings made before the gripper's label lack it: record them again (robobert collect) or "
                "train without the grounding loss (--grounding-weight 0)"
                if set(objects) < set(head) and set(head) - set(objects) == {GRIPPER} else "")
        raise ConfigError(f"the store labels objects {list(objects)}, the policy's grounding head {list(head)}{hint}")


def grounding_frames(tc: Any, data_cfg: Any, policy: Any, dataset: Any) -> Any | None:
    """The sampler of ``tc.grounding_frames`` labelled still frames per micro-batch from ``data_cfg.grounding_frames``
    (None when ``tc.grounding_frames`` is 0); refuses (ConfigError) a folder the policy or the store cannot use."""
    from robobert.data.grounding_frames import GroundingFrames, GroundingFrameSampler, instructions_by_object
    from robobert.data.sources import DataError

    if not tc.grounding_frames:
        return None
    head = tuple(policy.config.grounding.objects)
    if not head:
        raise ConfigError(f"train.grounding_frames={tc.grounding_frames} needs a policy with a grounding head "
                          "(grounding.objects)")
    if not data_cfg.grounding_frames:
        raise ConfigError(f"train.grounding_frames={tc.grounding_frames} needs data.grounding_frames, a folder "
                          "written by robobert grounding-frames")
    try:
        frames = GroundingFrames(data_cfg.grounding_frames)
        frames.check_matches(head, {c: dataset.frames.get(c, 0, 1).shape[1:3] for c in policy.config.cameras})
    except DataError as e:
        raise ConfigError(str(e)) from e
    instructions = instructions_by_object(dataset.pool)
    if not instructions:
        raise ConfigError(f"grounding frames need instructions that name an object; the training tasks "
                          f"{list(dataset.pool.tasks)} name none")
    return GroundingFrameSampler(frames, tc.grounding_frames, instructions, tuple(policy.config.cameras),
                                 data_cfg.image_sizes, seed=tc.seed, mirror=tc.grounding_frames_mirror)


def instruction_contrast(tc: Any, dataset: Any) -> Any | None:
    """The sampler of the instruction contrast's sentences from the stage's language pool (None when
    ``tc.instruction_contrast`` is 0); refuses (ConfigError) a pool with one task."""
    from robobert.data.language import InstructionContrastSampler

    if not tc.instruction_contrast:
        return None
    try:
        return InstructionContrastSampler(dataset.pool, tc.instruction_contrast_sentences, seed=tc.seed)
    except ValueError as err:
        raise ConfigError(f"train.instruction_contrast={tc.instruction_contrast}: {err}") from None


def _saved_policy(run_cfg: RunConfig, init_from: str | Path, main: bool = True) -> Any:
    """The policy saved at ``init_from``, with the configuration saved there (its weights are built for it);
    where the run's ``policy`` section says otherwise, the main process names the fields not applied."""
    policy = RoboBERTPolicy.from_pretrained(init_from)
    changes = config_changes(policy.config, run_cfg.policy)
    if main and changes:
        shown = ", ".join(f"{k}={new!r} (kept {old!r})" for k, old, new in changes[:6])
        more = f" and {len(changes) - 6} more" if len(changes) > 6 else ""
        print(f"[robobert] the policy starts from {init_from} with the configuration saved there; the run's "
              f"policy section differs and is not applied: {shown}{more}", flush=True)
    return policy


def _build_policy(run_cfg: RunConfig, saved: Any | None, train_ds: Any) -> Any:
    """The stage's policy (``saved``, or a fresh one of ``run_cfg.policy``), fed the data's action (and
    proprioception) statistics."""
    policy = RoboBERTPolicy(run_cfg.policy) if saved is None else saved
    action_dim = len(train_ds.action_stats["min"])
    if action_dim != policy.config.action_dim:
        raise ConfigError(f"the data's actions have {action_dim} dimensions but the policy's action_dim is "
                          f"{policy.config.action_dim}; set policy.action_dim to {action_dim}")
    stats = dict(train_ds.action_stats)
    check_raw_action_range(policy.config.normalization, stats,
                           policy.config.diffusion.clip_sample_range if policy.config.diffusion.clip_sample else None)
    if policy.config.proprio_dim:  # the policy standardises its proprioception with the data's statistics
        sel = list(policy.config.proprio_selection())
        stats.update({k: v[sel] for k, v in train_ds.proprio_stats.items()})
    policy.set_action_stats(stats)
    return policy


def build_stage(name: str, run_cfg: RunConfig, stage_dir: str | Path, accelerator: Any,
                init_from: str | Path | None = None) -> StageSetup:
    """Seed this process, then build stage ``name`` of ``run_cfg`` (see the module docstring)."""
    stage = run_cfg.stage(name)
    tc = stage.train
    device = accelerator.device
    rank, world = accelerator.process_index, accelerator.num_processes
    torch.manual_seed(tc.seed * 1000 + rank)
    saved = None if init_from is None else _saved_policy(run_cfg, init_from, main=rank == 0)
    # the data the policy that trains consumes: a saved one's cameras, timing, input sizes and proprioception
    # (not the run's policy section), a fresh one's as the run's data config already has them
    policy_cfg = run_cfg.policy if saved is None else saved.config
    data_cfg = run_cfg.data if saved is None else data_for_policy(run_cfg.data, policy_cfg)
    if device.type == "cuda":  # the GPU resizes whole batches faster than the workers resize samples
        data_cfg = data_cfg.replace(image_sizes={})
    train_ds, val_ds = build_datasets(data_cfg, policy_cfg, language=stage.language)
    tc = tc.resolve_steps(len(train_ds), world)
    policy = _build_policy(run_cfg, saved, train_ds)
    check_grounding(tc, policy, train_ds)
    frames = grounding_frames(tc, data_cfg, policy, train_ds)
    instructions = instruction_contrast(tc, train_ds)
    policy.demonstrations = record_of_store(train_ds.frames)  # exported with every policy folder
    policy.freeze(stage.freezing)
    groups = policy.parameter_groups(tc)
    policy.to(device)
    optimizer = build_optimizer(groups, tc)
    scheduler = build_scheduler(optimizer, tc)
    augmenter, aug_gen = make_augmenter(run_cfg.data.augment.for_stage(name), device, tc.seed * 1000 + rank + 1)
    step_module, optimizer = accelerator.prepare(TrainStep(policy, augmenter, aug_gen), optimizer)
    return StageSetup(name, run_cfg, stage, tc, Path(stage_dir), accelerator, train_ds, val_ds, policy, optimizer,
                      scheduler, EMA(policy, tc.ema), step_module, {"augment": aug_gen}, configured_rates(optimizer),
                      frames, instructions)


def starting_point(setup: StageSetup, resume: bool) -> StartingPoint:
    """With ``resume``, restore the newest checkpoint of the stage into ``setup``'s live objects (after
    checking the run's configuration against it); without, remove the stage's old checkpoints. Collective."""
    s, tc = setup, setup.tc
    start = StartingPoint()
    found = latest_checkpoint(s.ckpt_root) if resume else None
    if found is not None:
        notes = check_against_checkpoint(found, s.run_cfg, s.name, tc)  # before loading: an edited policy is named
        state = load_checkpoint(found, model=s.policy, ema=s.ema, optimizer=s.optimizer, scheduler=s.scheduler,
                                accelerator=s.accelerator, generators=s.generators)
        apply_rates(s.optimizer, s.scheduler, s.rates, tc)
        # the losses since the last log line, so the first line after a resume averages the same steps
        start = StartingPoint(state.step, state.position, [float(v) for v in state.extra.get("window_loss", [])],
                              found)
        if s.main and notes:
            print(f"[robobert] {s.name}: resuming at step {start.step} of {tc.steps} with {'; '.join(notes)}",
                  flush=True)
    elif s.main and s.ckpt_root.exists() and not resume:
        shutil.rmtree(s.ckpt_root)
    s.accelerator.wait_for_everyone()
    return start
