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
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import shutil
import signal
import threading
import time
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import DataLoader
from tqdm.auto import tqdm

from robobert.config import ConfigError
from robobert.files import atomic_write_json, move_files_into
from robobert.policy.normalize import check_raw_action_range
from robobert.train.batches import TrainStep, check_batch, to_device
from robobert.train.checkpoint import latest_checkpoint, load_checkpoint, save_checkpoint
from robobert.train.config import RunConfig, StageConfig
from robobert.train.ema import EMA
from robobert.train.logging import CSV_NAME, PNG_NAME, MetricsLogger, plot_loss_curve
from robobert.train.optim import build_optimizer, build_scheduler
from robobert.train.resume import apply_rates, check_against_checkpoint, configured_rates, stage_length
from robobert.train.sampler import BatchStream, DataPosition, SeededSamples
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
    tmp = folder.with_name(f".tmp-{folder.name}")
    if tmp.exists():
        shutil.rmtree(tmp)
    policy.save_pretrained(tmp)
    move_files_into(tmp, folder)
    return folder


def make_augmenter(cfg: Any, device: torch.device, seed: int) -> tuple[Any, torch.Generator]:
    """The data area's batched augmenter and the generator of its draws, on the training device."""
    from robobert.data import Augmenter

    return Augmenter(cfg), torch.Generator(device=device).manual_seed(seed)


# ------------------------------------------------------------------------------------- the loop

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
    from robobert.runtime.threads import ThreadGovernor

    from robobert.data import build_datasets
    from robobert.policy import RoboBERTPolicy

    stage: StageConfig = run_cfg.stage(name)
    tc = stage.train
    stage_dir = Path(stage_dir)
    ckpt_root = stage_dir / "checkpoints"
    main = accelerator.is_main_process
    device = accelerator.device
    rank, world = accelerator.process_index, accelerator.num_processes

    torch.manual_seed(tc.seed * 1000 + rank)
    data_cfg = run_cfg.data
    if device.type == "cuda":  # the GPU resizes whole batches faster than the workers resize samples
        data_cfg = data_cfg.replace(image_sizes={})
    train_ds, val_ds = build_datasets(data_cfg, run_cfg.policy, language=stage.language)
    tc = tc.resolve_steps(len(train_ds), world)
    if init_from is not None:
        policy = RoboBERTPolicy.from_pretrained(init_from)
    else:
        policy = RoboBERTPolicy(run_cfg.policy)
    action_dim = len(train_ds.action_stats["min"])
    if action_dim != policy.config.action_dim:
        raise ConfigError(f"the data's actions have {action_dim} dimensions but the policy's action_dim is "
                          f"{policy.config.action_dim}; set policy.action_dim to {action_dim}")
    stats = dict(train_ds.action_stats)
    check_raw_action_range(policy.config.normalization, stats,
                           policy.config.diffusion.clip_sample_range if policy.config.diffusion.clip_sample else None)
    if policy.config.proprio_dim:  # the policy standardises its proprioception with the data's statistics
        p = policy.config.proprio_dim
        stats.update({k: v[:p] for k, v in train_ds.proprio_stats.items()})
    policy.set_action_stats(stats)
    check_grounding(tc, policy, train_ds)
    from robobert.policy.demonstrations import record_of_store

    policy.demonstrations = record_of_store(train_ds.frames)  # exported with every policy folder
    policy.apply_freezing(stage.freeze)
    groups = policy.parameter_groups(tc)
    policy.to(device)
    optimizer = build_optimizer(groups, tc)
    scheduler = build_scheduler(optimizer, tc)
    augmenter, aug_gen = make_augmenter(run_cfg.data.augment.for_stage(name), device, tc.seed * 1000 + rank + 1)
    generators = {"augment": aug_gen}
    step_module = TrainStep(policy, augmenter, aug_gen)
    step_module, optimizer = accelerator.prepare(step_module, optimizer)
    ema = EMA(policy, tc.ema)
    rates = configured_rates(optimizer)

    start_step, position, resumed_from, window_loss = 0, DataPosition(), None, []
    found = latest_checkpoint(ckpt_root) if resume else None
    if found is not None:
        notes = check_against_checkpoint(found, run_cfg, name, tc)  # before loading: an edited policy is named
        state = load_checkpoint(found, model=policy, ema=ema, optimizer=optimizer, scheduler=scheduler,
                                accelerator=accelerator, generators=generators)
        start_step, position, resumed_from = state.step, state.position, state.step
        apply_rates(optimizer, scheduler, rates, tc)
        # the losses since the last log line, so the first line after a resume averages the same steps
        window_loss = [float(v) for v in state.extra.get("window_loss", [])]
        if main and notes:
            print(f"[robobert] {name}: resuming at step {start_step} of {tc.steps} with {'; '.join(notes)}",
                  flush=True)
    elif main and ckpt_root.exists() and not resume:
        shutil.rmtree(ckpt_root)
    accelerator.wait_for_everyone()

    if main:
        stage_dir.mkdir(parents=True, exist_ok=True)
        (stage_dir / DONE).unlink(missing_ok=True)
    logger = MetricsLogger(stage_dir, enabled=main, tensorboard=tc.tensorboard, wandb=tc.wandb,
                           resume_step=start_step, run_name=f"{Path(run_cfg.out).name}-{name}",
                           config=run_cfg.to_dict())
    stream = BatchStream(train_ds, batch_size=tc.batch_size, seed=tc.seed, num_workers=tc.num_workers,
                         start=position, rank=rank, world_size=world, pin_memory=device.type == "cuda")
    autocast_dtype = resolve_precision(tc.precision, device)
    trainable = [p for p in policy.parameters() if p.requires_grad]
    max_norm = tc.grad_clip if tc.grad_clip is not None else float("inf")
    governor = ThreadGovernor(threads) if threads is not None and device.type == "cpu" and world == 1 else None
    bar = tqdm(total=tc.steps, initial=start_step, desc=name, disable=not (main and progress),
               dynamic_ncols=True, unit="step")

    def autocast():
        if autocast_dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(device_type=device.type, dtype=autocast_dtype)

    def val_batches():
        if val_ds is None:
            return []
        return DataLoader(SeededSamples(val_ds, tc.seed + 1, 0), batch_size=tc.batch_size, shuffle=False,
                          num_workers=0)

    def run_validation(step: int) -> dict[str, float]:
        if not main or val_ds is None or tc.val_batches == 0:
            return {}
        with autocast():
            metrics = validate(ema.model, val_batches(), device=device, seed=tc.seed,
                               max_batches=tc.val_batches)
        logger.log(step, metrics)
        return metrics

    def checkpoint(step: int) -> Path:
        return save_checkpoint(ckpt_root, step, model=policy, ema=ema, optimizer=optimizer, scheduler=scheduler,
                               position=stream.position, accelerator=accelerator, keep=tc.keep_checkpoints,
                               generators=generators, extra={"stage": name, "run": str(run_cfg.out),
                                                             "run_config": run_cfg.to_dict(),
                                                             "window_loss": list(window_loss)})

    step = start_step
    last_saved = start_step if found is not None else -1
    t_compute = t_data = 0.0
    samples = 0
    val_metrics: dict[str, float] = {}
    checked = False
    policy.train()
    with _StopFlag() as stop_flag:
        try:
            while step < tc.steps:
                t_step0 = time.perf_counter()
                wait = 0.0
                losses = []
                logs: dict[str, float] = {}
                for micro in range(tc.grad_accum):
                    t0 = time.perf_counter()
                    batch = next(stream)
                    if not checked:
                        check_batch(batch, policy.config.cameras)
                        checked = True
                    batch = to_device(batch, device)
                    wait += time.perf_counter() - t0
                    sync = micro == tc.grad_accum - 1
                    ctx = contextlib.nullcontext() if sync else accelerator.no_sync(step_module)
                    with ctx:
                        with autocast():
                            loss, logs = step_module(batch, grounding_weight=tc.grounding_weight,
                                                     action_loss=step >= tc.grounding_only_steps)
                        value = float(loss.detach())
                        bad = not math.isfinite(value)
                        if world > 1:  # one all-reduce: any rank's NaN or Ctrl-C, and the global mean loss
                            flags = torch.tensor([float(bad), float(stop_flag.requested), 0.0 if bad else value],
                                                 device=device, dtype=torch.float64)
                            flags = accelerator.reduce(flags, reduction="sum")
                            bad, stop_flag.requested = bool(flags[0] > 0), bool(flags[1] > 0)
                            value = value if bad else float(flags[2]) / world
                        if bad:
                            raise NonFiniteLossError(_nonfinite_message(name, "loss", value, step + 1, ckpt_root))
                        accelerator.backward(loss / tc.grad_accum)
                    losses.append(value)
                grad_norm = float(accelerator.clip_grad_norm_(trainable, max_norm))
                if not math.isfinite(grad_norm):
                    raise NonFiniteLossError(_nonfinite_message(name, "gradient norm", grad_norm, step + 1, ckpt_root))
                optimizer.step()
                scheduler.step()
                optimizer.zero_grad(set_to_none=True)
                decay = ema.update(policy)
                step += 1
                changed = governor.tick() if governor is not None else None
                if changed is not None and main and progress:
                    tqdm.write(f"[robobert] {changed.describe()}")
                dt = time.perf_counter() - t_step0
                if step - start_step > 1:  # the first step of a session warms up; not timed
                    t_compute += dt - wait
                    t_data += wait
                    samples += tc.samples_per_step * world
                window_loss.append(sum(losses) / len(losses))
                bar.update(1)
                if step % tc.log_every == 0 or step == tc.steps:
                    lrs = {f"train/lr_{g.get('name', i)}": g["lr"] for i, g in enumerate(optimizer.param_groups)}
                    metrics = {"train/loss": sum(window_loss) / len(window_loss), "train/grad_norm": grad_norm,
                               "train/ema_decay": decay, "time/step_s": dt, "time/data_wait_s": wait,
                               **lrs, **{f"train/{k}": float(v) for k, v in logs.items() if k != "loss"}}
                    logger.log(step, metrics)
                    bar.set_postfix(loss=f"{metrics['train/loss']:.4f}", lr=f"{optimizer.param_groups[0]['lr']:.2e}",
                                    step_s=f"{dt:.3f}", data=f"{wait / max(dt, 1e-9):.0%}")
                    window_loss = []
                if tc.val_every and step % tc.val_every == 0 and step < tc.steps:
                    val_metrics = run_validation(step)
                stopping = stop_flag.requested or (stop_after is not None and step - start_step >= stop_after)
                if step % tc.checkpoint_every == 0 or step == tc.steps or stopping:
                    checkpoint(step)
                    last_saved = step
                if stopping and step < tc.steps:
                    bar.close()
                    logger.close()
                    return StageResult(name, stage_dir, None, step, False, resumed_from,
                                       samples_per_s=_rate(samples, t_compute + t_data),
                                       data_wait_share=_share(t_data, t_compute + t_data))
        finally:
            bar.close()
            stream.close()
    if last_saved != step:
        checkpoint(step)
    val_metrics = run_validation(step) or val_metrics
    policy_dir = stage_dir / "policy"
    if main:
        export_policy(ema.model, policy_dir)
        logger.close()
        plot_loss_curve(stage_dir / CSV_NAME, stage_dir / PNG_NAME, title=f"{name}: {Path(run_cfg.out).name}")
        summary = {"stage": name, "steps": step, "length": stage_length(stage.train), "policy": "policy",
                   "validation": val_metrics,
                   "samples_per_s": _rate(samples, t_compute + t_data),
                   "data_wait_share": _share(t_data, t_compute + t_data)}
        atomic_write_json(stage_dir / DONE, summary)
    else:
        logger.close()
    accelerator.wait_for_everyone()
    return StageResult(name, stage_dir, policy_dir, step, True, resumed_from, val_metrics,
                       samples_per_s=_rate(samples, t_compute + t_data),
                       data_wait_share=_share(t_data, t_compute + t_data))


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
        raise ConfigError(f"the store labels objects {list(objects)}, the policy's grounding head {list(head)}")


def _rate(samples: int, seconds: float) -> float:
    return samples / seconds if seconds > 0 else float("nan")


def _share(part: float, total: float) -> float:
    return part / total if total > 0 else float("nan")


def _nonfinite_message(stage: str, what: str, value: float, step: int, ckpt_root: Path) -> str:
    last = latest_checkpoint(ckpt_root)
    keep = f"the last good checkpoint is {last}" if last else "no checkpoint had been written yet"
    return (f"{stage}: the {what} is {value} at optimizer step {step}; training stopped ({keep}). "
            f"Lower the learning rate or check the data, then re-run with --resume (e.g. --resume --lr SMALLER).")
