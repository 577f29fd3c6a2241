"""What a resumed run may change, and how the changes it may make are applied.

A checkpoint records the full ``RunConfig`` it was trained with. On ``--resume`` the configuration
given (``run_config.json``, possibly edited, plus command-line options) is compared with it:

- **May change** (applied, and reported): a stage's length (``steps`` / ``epochs`` / ``max_steps``: the cosine
  schedule is laid over the new length from the resumed step on; a finished last stage is extended
  from its final checkpoint), its learning rates (``lr``, ``encoder_lr``: written into the optimizer's
  parameter groups and the schedule's base rates), and what only changes bookkeeping
  (:data:`BOOKKEEPING`: checkpoint / validation / log cadence, workers, loggers, precision) and ``out``
  (a moved run folder).
- **Refused** with a :class:`~robobert.config.ConfigError` naming the fields: everything else. The
  seed, batch size, gradient accumulation, data and augmentation settings fix the exact data order
  and samples; the policy config fixes the architecture the weights belong to; the optimizer's other
  settings and the recipe define the run. Start a new run folder to change them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from robobert.config import ConfigError
from robobert.train.checkpoint import read_extra, read_trainer_state
from robobert.train.config import RunConfig, TrainConfig
from robobert.train.optim import lr_factor

LENGTH = ("steps", "epochs", "max_steps")
RATES = ("lr", "encoder_lr")
BOOKKEEPING = ("checkpoint_every", "keep_checkpoints", "val_every", "val_batches", "log_every", "num_workers",
               "tensorboard", "wandb", "precision")
ANYWHERE = ("out",)


def _flatten(data: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(data, dict):
        out: dict[str, Any] = {}
        for k, v in data.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: data}


def config_changes(old: Any, new: Any) -> list[tuple[str, Any, Any]]:
    """``[(dotted field, old value, new value), ...]`` of every field that differs."""
    a, b = _flatten(old.to_dict()), _flatten(new.to_dict())
    return [(k, a.get(k), b.get(k)) for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]


def _allowed(field: str) -> bool:
    if field in ANYWHERE:
        return True
    parts = field.split(".")
    return len(parts) == 3 and parts[1] == "train" and parts[2] in (*LENGTH, *RATES, *BOOKKEEPING)


def check_resume(old: RunConfig, new: RunConfig, where: str) -> list[str]:
    """Raise ConfigError if ``new`` changes a field a resume may not change; else the notes (one per
    change that matters: length and learning rates). ``where`` names the recorded configuration."""
    changes = config_changes(old, new)
    refused = [c for c in changes if not _allowed(c[0])]
    if refused:
        listed = "; ".join(f"{k}: {a!r} -> {b!r}" for k, a, b in refused[:6])
        more = f" (+{len(refused) - 6} more)" if len(refused) > 6 else ""
        raise ConfigError(f"a resumed run may change only stage lengths (--steps/--epochs), learning rates "
                          f"(--lr/--encoder-lr) and bookkeeping; this one changes {listed}{more} against {where}; "
                          "undo that, or start a new run folder (--init-from a policy to keep its weights)")
    return [f"{k}: {a!r} -> {b!r}" for k, a, b in changes
            if k.split(".")[-1] in (*LENGTH, *RATES) and k not in ANYWHERE]


def stage_length(tc: TrainConfig) -> dict[str, Any]:
    """The length fields of a stage's config as written (``epochs`` not yet resolved to steps)."""
    return {"steps": tc.steps, "epochs": tc.epochs, "max_steps": tc.max_steps}


def check_against_checkpoint(path: Path, run_cfg: RunConfig, stage: str, tc: TrainConfig) -> list[str]:
    """Compare ``run_cfg`` with the configuration the checkpoint at ``path`` was trained with: refused
    changes raise ConfigError, a stage already past its new length too; returns the notes of the rest.
    ``tc`` is the stage's config with its steps resolved. Checkpoints of earlier versions record no
    configuration and are only checked for the length."""
    recorded = read_extra(path).get("run_config")
    notes: list[str] = []
    if isinstance(recorded, dict):
        try:
            old = RunConfig.from_dict(recorded)
        except ConfigError:
            old = None  # recorded by another version of the config: the weights' load still checks shapes
        if old is not None:
            notes = check_resume(old, run_cfg, f"the checkpoint {path}")
    check_length(path, stage, tc.steps)
    return notes


def check_length(path: Path, stage: str, steps: int) -> None:
    """Raise ConfigError when the checkpoint at ``path`` is past ``steps``, the stage's new length."""
    step = int(read_trainer_state(path).get("step", 0))
    if step > steps:
        raise ConfigError(f"{stage} is already at step {step} ({path}) but its length is now {steps} steps; "
                          f"a resume can extend a stage, not cut it: give --steps >= {step}")


def configured_rates(optimizer: torch.optim.Optimizer) -> list[float]:
    """The base learning rate of each parameter group as built from this run's config (call before
    a checkpoint's state overwrites them)."""
    return [float(g.get("initial_lr", g["lr"])) for g in optimizer.param_groups]


def apply_rates(optimizer: torch.optim.Optimizer, scheduler: Any, rates: list[float], tc: TrainConfig) -> None:
    """Make ``rates`` the groups' base rates after a checkpoint was restored, and set each group's
    current rate from the schedule at the restored step (unchanged rates give the same numbers)."""
    if len(rates) != len(optimizer.param_groups):
        raise ConfigError(f"the checkpoint's optimizer has {len(optimizer.param_groups)} parameter groups, this "
                          f"stage {len(rates)}")
    factor = lr_factor(scheduler.last_epoch, tc)
    for i, (group, rate) in enumerate(zip(optimizer.param_groups, rates)):
        group["initial_lr"] = rate
        scheduler.base_lrs[i] = rate
        group["lr"] = rate * factor
    scheduler._last_lr = [g["lr"] for g in optimizer.param_groups]
