"""Exponential moving average (EMA) of a model's weights, updated after every optimizer step.

The EMA copy is what validation runs and what every checkpoint exports as its policy folder. Two
decay schedules are offered:

- ``"power"`` (Diffusion Policy's warm-up): ``decay(k) = 1 - (1 + k / inv_gamma) ** -power`` for the
  ``k``-th update after ``update_after_step``, clamped to ``[min_decay, max_decay]``; it starts at
  0 (the EMA follows the raw weights) and approaches ``max_decay``.
- ``"fixed"``: a constant ``decay`` after ``update_after_step`` updates (0 before).

Parameters that do not require gradients (frozen for the stage) keep the value they had when the EMA
was created, which is the raw one; buffers are copied at every update.
"""

from __future__ import annotations

import copy
import dataclasses
from typing import Literal

import torch
from torch import nn

from robobert.config import Config, require


@dataclasses.dataclass
class EMAConfig(Config):
    """How the EMA of the weights evolves. ``enabled=False`` exports the raw weights instead."""

    enabled: bool = True
    schedule: Literal["power", "fixed"] = "power"
    decay: float = 0.999          # the "fixed" schedule's decay
    power: float = 0.75           # the "power" schedule's exponent
    inv_gamma: float = 1.0
    min_decay: float = 0.0
    max_decay: float = 0.9999
    update_after_step: int = 0    # updates before this one copy the raw weights (decay 0)

    def validate(self) -> None:
        require(0.0 <= self.decay < 1.0, f"ema.decay must be in [0, 1), got {self.decay}")
        require(0.0 <= self.min_decay <= self.max_decay < 1.0,
                f"ema needs 0 <= min_decay <= max_decay < 1, got {self.min_decay}, {self.max_decay}")
        require(self.power > 0, f"ema.power must be positive, got {self.power}")
        require(self.inv_gamma > 0, f"ema.inv_gamma must be positive, got {self.inv_gamma}")
        require(self.update_after_step >= 0, "ema.update_after_step must be >= 0")


def ema_decay(cfg: EMAConfig, num_updates: int) -> float:
    """The decay used by the ``num_updates``-th update (1-based) under ``cfg``'s schedule."""
    k = num_updates - cfg.update_after_step - 1
    if k <= 0:
        return 0.0
    if cfg.schedule == "fixed":
        return cfg.decay
    value = 1.0 - (1.0 + k / cfg.inv_gamma) ** -cfg.power
    return float(min(max(value, cfg.min_decay), cfg.max_decay))


class EMA:
    """A shadow copy of ``model`` whose floating-point parameters track an exponential average.

    ``ema.model`` is a full module of the same class (same config, same methods), kept in
    ``eval()`` mode and never given gradients; ``update(model)`` is called once per optimizer step.
    """

    def __init__(self, model: nn.Module, cfg: EMAConfig):
        self.cfg = cfg
        self.model = copy.deepcopy(model).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.num_updates = 0
        self.last_decay = 0.0

    @torch.no_grad()
    def update(self, model: nn.Module) -> float:
        """Fold the current weights of ``model`` (same architecture) into the average; returns the decay.

        Parameters that do not require gradients are frozen for the whole stage and were copied when
        the EMA was created, so they are skipped; buffers are copied.
        """
        self.num_updates += 1
        decay = ema_decay(self.cfg, self.num_updates) if self.cfg.enabled else 0.0
        self.last_decay = decay
        shadow = dict(self.model.named_parameters())
        pairs = [(shadow[name], p.detach()) for name, p in model.named_parameters() if p.requires_grad]
        if pairs:
            targets, sources = [s for s, _ in pairs], [p for _, p in pairs]
            if decay == 0.0:
                torch._foreach_copy_(targets, sources)
            else:
                torch._foreach_lerp_(targets, sources, 1.0 - decay)
        shadow_buffers = dict(self.model.named_buffers())
        for name, b in model.named_buffers():
            if name in shadow_buffers:
                shadow_buffers[name].copy_(b)
        return decay

    def state_dict(self) -> dict[str, torch.Tensor]:
        """The shadow weights (tensors only; ``num_updates`` is saved by the checkpoint separately)."""
        return {k: v.detach() for k, v in self.model.state_dict().items()}

    def load_state_dict(self, state: dict[str, torch.Tensor], num_updates: int) -> None:
        self.model.load_state_dict(state, strict=True)
        self.num_updates = int(num_updates)
