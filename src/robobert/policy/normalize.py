"""Action (and optional proprioception) normalisation, stored as buffers inside the checkpoint.

Mode ``"limits"`` maps each action dimension's [min, max] linearly to [-1, 1] (a constant dimension
maps to 0); ``"none"`` passes actions through. Proprioception is standardised with ``proprio_mean``
and ``proprio_std`` when those statistics are given, else passed through.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np
import torch
from torch import nn

_EPS = 1e-6


def safe_std(std):
    """A standard deviation to divide by: entries below 1e-6 (a constant dimension) become 1, so that
    dimension passes through centred instead of being blown up. numpy array or torch tensor."""
    if isinstance(std, torch.Tensor):
        return torch.where(std < _EPS, torch.ones_like(std), std)
    std = np.asarray(std)
    return np.where(std < _EPS, 1.0, std).astype(std.dtype if std.dtype.kind == "f" else np.float32)


def _vector(stats: Mapping, key: str, size: int) -> torch.Tensor:
    value = torch.as_tensor(np.asarray(stats[key], dtype=np.float32))
    if value.shape != (size,):
        raise ValueError(f"action stats {key!r} must have shape ({size},), got {tuple(value.shape)}")
    if not torch.isfinite(value).all():
        raise ValueError(f"action stats {key!r} contain NaN or inf: {value.tolist()}")
    return value


class Normalizer(nn.Module):
    """Buffers ``action_min/max/mean/std (A,)``, ``proprio_mean/std (P,)`` and ``stats_set``."""

    def __init__(self, action_dim: int, proprio_dim: int, mode: str = "limits"):
        super().__init__()
        self.mode = mode
        self.action_dim = action_dim
        self.proprio_dim = proprio_dim
        self.register_buffer("action_min", -torch.ones(action_dim))
        self.register_buffer("action_max", torch.ones(action_dim))
        self.register_buffer("action_mean", torch.zeros(action_dim))
        self.register_buffer("action_std", torch.ones(action_dim))
        self.register_buffer("proprio_mean", torch.zeros(proprio_dim))
        self.register_buffer("proprio_std", torch.ones(proprio_dim))
        self.register_buffer("stats_set", torch.zeros((), dtype=torch.bool))

    def set_stats(self, stats: Mapping) -> None:
        """``stats``: ``min``, ``max`` (required for "limits"), ``mean``, ``std`` of shape (A,), numpy or
        tensor; optional ``proprio_mean``, ``proprio_std`` of shape (P,)."""
        if not isinstance(stats, Mapping):
            raise TypeError(f"action stats must be a mapping, got {type(stats).__name__}")
        a = self.action_dim
        required = ("min", "max") if self.mode == "limits" else ()
        missing = [k for k in required if k not in stats]
        if missing:
            raise ValueError(f"action stats lack {missing} (normalisation mode {self.mode!r}); got keys {sorted(stats)}")
        if "min" in stats and "max" in stats:
            lo, hi = _vector(stats, "min", a), _vector(stats, "max", a)
            if (hi < lo).any():
                raise ValueError(f"action stats: max < min in dimension(s) {torch.nonzero(hi < lo).flatten().tolist()}")
            self.action_min.copy_(lo)
            self.action_max.copy_(hi)
        if "mean" in stats:
            self.action_mean.copy_(_vector(stats, "mean", a))
        if "std" in stats:
            self.action_std.copy_(_vector(stats, "std", a))
        if self.proprio_dim and "proprio_mean" in stats:
            self.proprio_mean.copy_(_vector(stats, "proprio_mean", self.proprio_dim))
            std = _vector(stats, "proprio_std", self.proprio_dim) if "proprio_std" in stats else torch.ones(self.proprio_dim)
            self.proprio_std.copy_(safe_std(std))
        self.stats_set.fill_(True)

    def stats(self) -> dict[str, np.ndarray]:
        out = {k: getattr(self, f"action_{k}").cpu().numpy() for k in ("min", "max", "mean", "std")}
        if self.proprio_dim:
            out["proprio_mean"] = self.proprio_mean.cpu().numpy()
            out["proprio_std"] = self.proprio_std.cpu().numpy()
        return out

    def _check(self) -> None:
        if self.mode == "limits" and not bool(self.stats_set):
            raise RuntimeError("action statistics are not set: call policy.set_action_stats(train_ds.action_stats) "
                               "before training or acting (or use normalization='none')")

    def _affine(self) -> tuple[torch.Tensor, torch.Tensor]:
        span = self.action_max - self.action_min
        half = torch.where(span < _EPS, torch.ones_like(span), span / 2)
        return (self.action_max + self.action_min) / 2, half

    def normalize(self, actions: torch.Tensor) -> torch.Tensor:
        """Raw ``(..., A)`` -> normalised ``(..., A)``."""
        if self.mode == "none":
            return actions
        self._check()
        center, half = self._affine()
        out = (actions - center) / half
        return torch.where(self.action_max - self.action_min < _EPS, torch.zeros_like(out), out)

    def unnormalize(self, actions: torch.Tensor) -> torch.Tensor:
        """Normalised ``(..., A)`` -> raw ``(..., A)``."""
        if self.mode == "none":
            return actions
        self._check()
        center, half = self._affine()
        out = actions * half + center
        return torch.where(self.action_max - self.action_min < _EPS, center.expand_as(out), out)

    def normalize_proprio(self, proprio: torch.Tensor) -> torch.Tensor:
        return (proprio - self.proprio_mean) / self.proprio_std


def check_raw_action_range(mode: str, stats: Mapping, clip_range: float | None) -> None:
    """Raise ``ValueError`` when actions are passed through raw (``mode="none"``, the paper preset's
    choice for CALVIN's relative actions, which lie in [-1, 1]) but exceed the range the diffusion
    schedule clips sampled chunks to (``clip_range``; None: no clipping): every plan would be cut off."""
    if mode != "none" or clip_range is None:
        return
    lo, hi = float(np.min(stats["min"])), float(np.max(stats["max"]))
    if lo < -clip_range - 1e-4 or hi > clip_range + 1e-4:
        raise ValueError(f"the data's actions span [{lo:.3g}, {hi:.3g}] but policy.normalization='none' passes them "
                         f"raw to a diffusion that clips samples to +-{clip_range:g}: set policy.normalization="
                         f"'limits' (or diffusion.clip_sample=false)")
