"""The training loop of one stage, on Hugging Face Accelerate (CPU, one GPU, DDP over many).

One optimizer step = ``grad_accum`` micro-batches, each: device transfer -> augmentation -> language
encoding -> robotic mixup -> diffusion loss (docs/contracts.md), plus ``grounding_weight`` times the
object-grounding loss when the policy and the store support it (only the grounding loss during the
stage's first ``grounding_only_steps``), under bf16 autocast on GPUs. Then
gradient clipping, AdamW, the cosine schedule and the EMA update. Checkpoints every
``checkpoint_every`` steps and at the end; ``resume=True`` continues from the newest one exactly
(parameters, optimizer, schedule, EMA, RNG states and the data position are all restored).

A NaN/inf loss or gradient norm stops the stage with :class:`NonFiniteLossError`; no checkpoint is
written after it, so the last good one stays the newest. SIGINT (Ctrl-C) finishes the current step,
writes a checkpoint and returns; a second Ctrl-C aborts at once.

:func:`run_stage` reads top to bottom: :func:`~robobert.train.stage.build_stage` (datasets, policy,
optimizer, EMA, ...), :func:`~robobert.train.stage.starting_point` (a checkpoint restored, or a fresh
start), then a :class:`StageLoop` that steps (:meth:`StageLoop.run`) and ends the stage
(:meth:`StageLoop.result`), with one return.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import signal
import threading
import time
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import DataLoader
from tqdm.auto import tqdm

from robobert.files import atomic_write_json, writing_folder
from robobert.runtime.threads import ThreadGovernor
from robobert.train.batches import check_batch, to_device
from robobert.train.checkpoint import latest_checkpoint, save_checkpoint
from robobert.train.config import RunConfig
from robobert.train.logging import CSV_NAME, PNG_NAME, MetricsLogger, plot_loss_curve
from robobert.train.resume import stage_length
from robobert.train.sampler import BatchStream, SeededSamples
from robobert.train.stage import StageSetup, StartingPoint, build_stage, starting_point
from robobert.train.validation import validate

DONE = "DONE.json"


class NonFiniteLossError(RuntimeError):
    """The loss or the gradient norm became NaN/inf; the message names the stage and the step."""


@dataclasses.dataclass
class StageResult:
    """Outcome of :func:`run_stage`. ``completed`` is False when the stage stopped early (resumable)."""

    name: str
    folder: Path
    policy_dir: Path | None
    step: int
    completed: bool
    resumed_from: int | None = None
    metrics: dict[str, float] = dataclasses.field(default_factory=dict)
    samples_per_s: float = float("nan")
    data_wait_share: float = float("nan")


# ------------------------------------------------------------------------------------- helpers

def resolve_precision(precision: str, device: torch.device) -> torch.dtype | None:
    """The autocast dtype of ``precision`` on ``device`` (None: full fp32). "auto": bf16 on CUDA."""
    if precision == "fp32":
        return None
    if precision == "bf16":
        return torch.bfloat16
    if device.type == "cuda" and torch.cuda.is_bf16_supported():
        return torch.bfloat16
    return None


class _StopFlag:
    """Set by SIGINT (first Ctrl-C); the loop checkpoints and returns at the next step boundary."""

    def __init__(self) -> None:
        self.requested = False
        self._old = None

    def __enter__(self) -> "_StopFlag":
        if threading.current_thread() is threading.main_thread():
            self._old = signal.getsignal(signal.SIGINT)

            def handler(signum, frame):
                if self.requested:
                    raise KeyboardInterrupt
                self.requested = True
                print("\n[robobert] stopping after this step and writing a checkpoint "
                      "(Ctrl-C again to abort now)", flush=True)

            signal.signal(signal.SIGINT, handler)
        return self

    def __exit__(self, *exc) -> None:
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)


def export_policy(policy: Any, folder: Path) -> Path:
    """``policy.save_pretrained`` into ``folder``: written into a temporary folder, then each file moved
    in atomically; whatever else ``folder`` holds (evaluations, notes) is kept."""
    with writing_folder(folder, keep_others=True) as tmp:
        policy.save_pretrained(tmp)
    return folder


@dataclasses.dataclass
class StepStats:
    """What one optimizer step reports to the bookkeeping after it."""

    loss: float                          # mean over the step's micro-batches (over processes, too)
    grad_norm: float                     # before clipping
    ema_decay: float
    logs: dict[str, float]               # the last micro-batch's loss terms
    step_s: float                        # wall time of the whole step
    wait_s: float                        # of which waiting for data (and moving it to the device)


class _Throughput:
    """Samples per second and the share of the time spent waiting for data, over the timed steps."""

    def __init__(self) -> None:
        self.compute_s = self.data_s = 0.0
        self.samples = 0

    def add(self, step_s: float, wait_s: float, samples: int) -> None:
        self.compute_s += step_s - wait_s
        self.data_s += wait_s
        self.samples += samples

    @property
    def samples_per_s(self) -> float:
        total = self.compute_s + self.data_s
        return self.samples / total if total > 0 else float("nan")

    @property
    def data_wait_share(self) -> float:
        total = self.compute_s + self.data_s
        return self.data_s / total if total > 0 else float("nan")


class StageLoop:
    """The optimizer steps of one stage, from its starting point to its length or an early stop.

    :meth:`run` steps until the stage's length, or until a stop is asked for (Ctrl-C, ``stop_after``
    steps in this call), and says which. Every step is :meth:`optimizer_step`, then the bookkeeping of
    :meth:`after_step` (timing, log line, validation, checkpoint). :meth:`close` ends the progress bar and
    the data stream; :meth:`result` ends the stage (on completion: a last checkpoint if the last step had
    none, the final validation, the exported EMA policy, the loss curve and ``DONE.json``).
    """

    def __init__(self, setup: StageSetup, start: StartingPoint, *, stop_after: int | None = None,
                 progress: bool = True, threads: Any | None = None) -> None:
        s, tc = setup, setup.tc
        self.setup, self.tc, self.start, self.stop_after, self.progress = s, tc, start, stop_after, progress
        if s.main:
            s.folder.mkdir(parents=True, exist_ok=True)
            (s.folder / DONE).unlink(missing_ok=True)
        self.logger = MetricsLogger(s.folder, enabled=s.main, tensorboard=tc.tensorboard, wandb=tc.wandb,
                                    resume_step=start.step, run_name=f"{Path(s.run_cfg.out).name}-{s.name}",
                                    config=s.run_cfg.to_dict())
        self.stream = BatchStream(s.train_ds, batch_size=tc.batch_size, seed=tc.seed, num_workers=tc.num_workers,
                                  start=start.position, rank=s.rank, world_size=s.world,
                                  pin_memory=s.device.type == "cuda")
        self.autocast_dtype = resolve_precision(tc.precision, s.device)
        self.trainable = [p for p in s.policy.parameters() if p.requires_grad]
        self.max_norm = tc.grad_clip if tc.grad_clip is not None else float("inf")
        self.governor = (ThreadGovernor(threads) if threads is not None and s.device.type == "cpu" and s.world == 1
                         else None)
        self.bar = tqdm(total=tc.steps, initial=start.step, desc=s.name, disable=not (s.main and progress),
                        dynamic_ncols=True, unit="step")
        self.step = start.step
        self.window_loss = list(start.window_loss)   # per-step losses since the last log line
        self.last_saved = start.step if start.checkpoint is not None else -1
        self.throughput = _Throughput()
        self.val_metrics: dict[str, float] = {}
        self.batch_checked = False

    # ------------------------------------------------------------------------------ the steps
    def run(self, stop_flag: _StopFlag) -> bool:
        """Step until the stage's length or a requested stop; True when it stopped early (checkpointed)."""
        self.setup.policy.train()
        stopped = False
        while self.step < self.tc.steps and not stopped:
            stopped = self.after_step(self.optimizer_step(stop_flag), stop_flag)
        return stopped

    def autocast(self):
        if self.autocast_dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(device_type=self.setup.device.type, dtype=self.autocast_dtype)

    def _next_batch(self) -> dict[str, Any]:
        batch = next(self.stream)
        if not self.batch_checked:
            check_batch(batch, self.setup.policy.config.cameras)
            self.batch_checked = True
        return to_device(batch, self.setup.device)

    def _finite_loss(self, loss: torch.Tensor, stop_flag: _StopFlag) -> float:
        """The micro-batch's loss as a float (over several processes: the mean over them, in the one
        all-reduce that also shares any rank's Ctrl-C); raises NonFiniteLossError on NaN/inf anywhere."""
        s = self.setup
        value = float(loss.detach())
        bad = not math.isfinite(value)
        if s.world > 1:  # one all-reduce: any rank's NaN or Ctrl-C, and the global mean loss
            flags = torch.tensor([float(bad), float(stop_flag.requested), 0.0 if bad else value],
                                 device=s.device, dtype=torch.float64)
            flags = s.accelerator.reduce(flags, reduction="sum")
            bad, stop_flag.requested = bool(flags[0] > 0), bool(flags[1] > 0)
            value = value if bad else float(flags[2]) / s.world
        if bad:
            raise NonFiniteLossError(_nonfinite_message(s.name, "loss", value, self.step + 1, s.ckpt_root))
        return value

    def optimizer_step(self, stop_flag: _StopFlag) -> StepStats:
        """``grad_accum`` micro-batches, clipping, AdamW, the schedule and the EMA update; ``step`` + 1."""
        s, tc = self.setup, self.tc
        t_step0 = time.perf_counter()
        wait = 0.0
        losses = []
        logs: dict[str, float] = {}
        for micro in range(tc.grad_accum):
            t0 = time.perf_counter()
            batch = self._next_batch()
            wait += time.perf_counter() - t0
            sync = micro == tc.grad_accum - 1
            with contextlib.nullcontext() if sync else s.accelerator.no_sync(s.step_module):
                frames = (to_device(s.frames(self.step, micro, s.rank), s.device) if s.frames is not None
                          else None)
                instructions = s.instructions(self.step, micro, s.rank) if s.instructions is not None else None
                with self.autocast():
                    loss, logs = s.step_module(batch, grounding_weight=tc.grounding_weight,
                                               action_loss=self.step >= tc.grounding_only_steps, frames=frames,
                                               condition_dropout=tc.condition_dropout,
                                               diffusion_samples=tc.diffusion_samples,
                                               proprio_dropout=tc.proprio_dropout, instructions=instructions,
                                               instruction_weight=tc.instruction_contrast,
                                               instruction_temperature=tc.instruction_contrast_temperature)
                value = self._finite_loss(loss, stop_flag)
                s.accelerator.backward(loss / tc.grad_accum)
            losses.append(value)
        grad_norm = float(s.accelerator.clip_grad_norm_(self.trainable, self.max_norm))
        if not math.isfinite(grad_norm):
            raise NonFiniteLossError(_nonfinite_message(s.name, "gradient norm", grad_norm, self.step + 1, s.ckpt_root))
        s.optimizer.step()
        s.scheduler.step()
        s.optimizer.zero_grad(set_to_none=True)
        decay = s.ema.update(s.policy)
        self.step += 1
        changed = self.governor.tick() if self.governor is not None else None
        if changed is not None and s.main and self.progress:
            tqdm.write(f"[robobert] {changed.describe()}")
        return StepStats(sum(losses) / len(losses), grad_norm, decay, logs, time.perf_counter() - t_step0, wait)

    def after_step(self, stats: StepStats, stop_flag: _StopFlag) -> bool:
        """Timing, the log line, validation and the checkpoint of the step just made; True: stop now."""
        tc, step = self.tc, self.step
        if step - self.start.step > 1:  # the first step of a session warms up; not timed
            self.throughput.add(stats.step_s, stats.wait_s, tc.samples_per_step * self.setup.world)
        self.window_loss.append(stats.loss)
        self.bar.update(1)
        if step % tc.log_every == 0 or step == tc.steps:
            self._log_line(stats)
        if tc.val_every and step % tc.val_every == 0 and step < tc.steps:
            self.val_metrics = self.validate()
        stopping = stop_flag.requested or (self.stop_after is not None and step - self.start.step >= self.stop_after)
        if step % tc.checkpoint_every == 0 or step == tc.steps or stopping:
            self.checkpoint()
        return stopping and step < tc.steps

    def _log_line(self, stats: StepStats) -> None:
        optimizer = self.setup.optimizer
        lrs = {f"train/lr_{g.get('name', i)}": g["lr"] for i, g in enumerate(optimizer.param_groups)}
        metrics = {"train/loss": sum(self.window_loss) / len(self.window_loss), "train/grad_norm": stats.grad_norm,
                   "train/ema_decay": stats.ema_decay, "time/step_s": stats.step_s, "time/data_wait_s": stats.wait_s,
                   **lrs, **{f"train/{k}": float(v) for k, v in stats.logs.items() if k != "loss"}}
        self.logger.log(self.step, metrics)
        self.bar.set_postfix(loss=f"{metrics['train/loss']:.4f}", lr=f"{optimizer.param_groups[0]['lr']:.2e}",
                             step_s=f"{stats.step_s:.3f}", data=f"{stats.wait_s / max(stats.step_s, 1e-9):.0%}")
        self.window_loss = []

    # ------------------------------------------------------------------- validation, checkpoints
    def validate(self) -> dict[str, float]:
        """Validation of the EMA policy on the held-out batches (main process; {} when there are none)."""
        s, tc = self.setup, self.tc
        if not s.main or s.val_ds is None or tc.val_batches == 0:
            return {}
        batches = DataLoader(SeededSamples(s.val_ds, tc.seed + 1, 0), batch_size=tc.batch_size, shuffle=False,
                             num_workers=0)
        with self.autocast():
            metrics = validate(s.ema.model, batches, device=s.device, seed=tc.seed, max_batches=tc.val_batches)
        self.logger.log(self.step, metrics)
        return metrics

    def checkpoint(self) -> Path:
        s = self.setup
        path = save_checkpoint(s.ckpt_root, self.step, model=s.policy, ema=s.ema, optimizer=s.optimizer,
                               scheduler=s.scheduler, position=self.stream.position, accelerator=s.accelerator,
                               keep=self.tc.keep_checkpoints, generators=s.generators,
                               extra={"stage": s.name, "run": str(s.run_cfg.out), "run_config": s.run_cfg.to_dict(),
                                      "window_loss": list(self.window_loss)})
        self.last_saved = self.step
        return path

    # ---------------------------------------------------------------------------------- the end
    def close(self) -> None:
        self.bar.close()
        self.stream.close()

    def result(self, completed: bool) -> StageResult:
        """The stage's outcome; a completed stage is finished first (:meth:`_finish`), a stopped one
        only closes its log (its checkpoint is written)."""
        s = self.setup
        if completed:
            self._finish()
        else:
            self.logger.close()
        return StageResult(s.name, s.folder, s.folder / "policy" if completed else None, self.step, completed,
                           self.start.resumed_from, self.val_metrics if completed else {},
                           samples_per_s=self.throughput.samples_per_s,
                           data_wait_share=self.throughput.data_wait_share)

    def _finish(self) -> None:
        """A last checkpoint if the last step had none, the final validation, then (main process) the
        exported EMA policy, the loss curve and ``DONE.json``. Collective."""
        s = self.setup
        if self.last_saved != self.step:
            self.checkpoint()
        self.val_metrics = self.validate() or self.val_metrics
        if s.main:
            export_policy(s.ema.model, s.folder / "policy")
            self.logger.close()
            plot_loss_curve(s.folder / CSV_NAME, s.folder / PNG_NAME, title=f"{s.name}: {Path(s.run_cfg.out).name}")
            atomic_write_json(s.folder / DONE, {
                "stage": s.name, "steps": self.step, "length": stage_length(s.stage.train), "policy": "policy",
                "validation": self.val_metrics, "samples_per_s": self.throughput.samples_per_s,
                "data_wait_share": self.throughput.data_wait_share})
        else:
            self.logger.close()
        s.accelerator.wait_for_everyone()


# ------------------------------------------------------------------------------------- the stage

def run_stage(name: str, run_cfg: RunConfig, stage_dir: str | Path, accelerator: Any, *,
              init_from: str | Path | None = None, resume: bool = False, stop_after: int | None = None,
              progress: bool = True, threads: Any | None = None) -> StageResult:
    """Train stage ``name`` of ``run_cfg`` into ``stage_dir``; returns when done or stopped.

    ``init_from``: a policy folder whose weights (only) start this stage; None: a fresh policy of
    ``run_cfg.policy``. ``resume``: continue from the newest checkpoint in ``stage_dir`` if any.
    ``stop_after``: stop (with a checkpoint) after this many optimizer steps in this call, as a
    time-limited job would; the stage then reports ``completed=False``. ``threads``: the
    :class:`robobert.runtime.threads.ThreadChoice` in effect; unless it was asked for, the free cores
    are re-checked every few seconds and the thread count follows them (printed when it changes).
    """
    setup = build_stage(name, run_cfg, stage_dir, accelerator, init_from)
    loop = StageLoop(setup, starting_point(setup, resume), stop_after=stop_after, progress=progress, threads=threads)
    with _StopFlag() as stop_flag:
        try:
            stopped = loop.run(stop_flag)
        finally:
            loop.close()
    return loop.result(completed=not stopped)


def _nonfinite_message(stage: str, what: str, value: float, step: int, ckpt_root: Path) -> str:
    last = latest_checkpoint(ckpt_root)
    keep = f"the last good checkpoint is {last}" if last else "no checkpoint had been written yet"
    return (f"{stage}: the {what} is {value} at optimizer step {step}; training stopped ({keep}). "
            f"Lower the learning rate or check the data, then re-run with --resume (e.g. --resume --lr SMALLER).")
