"""AdamW with per-group learning rates and the cosine-with-warm-up schedule.

The parameter groups come from the policy (``policy.parameter_groups``): the policy knows which of
its parameters are pretrained encoders; this module only turns groups into an optimiser. The fused
AdamW kernel is used where the parameters' device supports it, else the multi-tensor (foreach) one.
"""

from __future__ import annotations

import math
import warnings
from typing import Any

import torch

from robobert.train.config import TrainConfig


def lr_factor(step: int, cfg: TrainConfig) -> float:
    """Multiplier of each group's base lr at optimizer step ``step`` (0-based).

    Linear warm-up from ``1 / (warmup_steps + 1)`` to 1 over ``warmup_steps`` steps, then cosine decay
    to ``min_lr_ratio`` at ``cfg.steps`` (or constant 1 with ``schedule="constant"``).
    """
    if step < cfg.warmup_steps:
        return (step + 1) / (cfg.warmup_steps + 1)
    if cfg.schedule == "constant":
        return 1.0
    span = max(1, cfg.steps - cfg.warmup_steps)
    progress = min(1.0, (step - cfg.warmup_steps) / span)
    return cfg.min_lr_ratio + (1.0 - cfg.min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


def _fused_supported(params: list[torch.Tensor]) -> bool:
    devices = {p.device.type for p in params}
    return all(p.is_floating_point() for p in params) and devices <= {"cuda", "cpu", "xpu", "mps"}


def build_optimizer(groups: list[dict[str, Any]], cfg: TrainConfig) -> torch.optim.AdamW:
    """AdamW over ``groups`` (dicts with ``params`` and optional ``lr`` / ``weight_decay`` / ``name``).

    Groups without trainable parameters are dropped; an empty result is an error (nothing would train).
    """
    kept = []
    for g in groups:
        params = [p for p in g["params"] if p.requires_grad]
        if params:
            kept.append({**g, "params": params})
    if not kept:
        raise ValueError("no trainable parameters: the freezing of this stage leaves nothing to optimise")
    kwargs: dict[str, Any] = {"lr": cfg.lr, "betas": tuple(cfg.betas), "eps": cfg.eps,
                              "weight_decay": cfg.weight_decay}
    all_params = [p for g in kept for p in g["params"]]
    want_fused = cfg.fused == "on" or (cfg.fused == "auto" and _fused_supported(all_params))
    if want_fused:
        try:
            return torch.optim.AdamW(kept, fused=True, **kwargs)
        except (RuntimeError, TypeError, ValueError) as e:
            if cfg.fused == "on":
                raise ValueError(f"fused AdamW is not available here: {e}") from e
            warnings.warn(f"fused AdamW unavailable ({e}); using the foreach implementation", stacklevel=2)
    return torch.optim.AdamW(kept, foreach=None, **kwargs)


def build_scheduler(optimizer: torch.optim.Optimizer, cfg: TrainConfig) -> torch.optim.lr_scheduler.LambdaLR:
    """A LambdaLR applying :func:`lr_factor` to every group's own base lr (per-group rates kept)."""
    return torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: lr_factor(step, cfg))
