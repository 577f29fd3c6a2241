"""Validation and conversion of the policy's inputs, with errors that name the problem.

Images: ``{cam: (B, To, H, W, 3)}`` uint8 or float in [0, 1] (numpy or tensor); proprioception
``(B, To, P)``; actions ``(B, T, A)``. Extra cameras are ignored; missing ones are an error.
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np
import torch


def as_tensor(value: Any, what: str) -> torch.Tensor:
    if isinstance(value, torch.Tensor):
        return value
    if isinstance(value, np.ndarray):
        if value.dtype == object:
            raise TypeError(f"{what}: object arrays are not supported")
        return torch.from_numpy(np.ascontiguousarray(value))
    raise TypeError(f"{what}: expected a numpy array or torch tensor, got {type(value).__name__}")


def check_finite(x: torch.Tensor, what: str) -> None:
    if x.is_floating_point() and not torch.isfinite(x).all():
        raise ValueError(f"{what} contains NaN or inf values")


def check_images(images: Any, cameras: tuple[str, ...], n_frames: int | None, batched: bool = True
                 ) -> dict[str, torch.Tensor]:
    """Validate camera frames; returns ``{cam: tensor}`` of shape ``(B, To, H, W, 3)`` (batched) or
    ``(H, W, 3)`` (one frame). ``n_frames`` None accepts any To."""
    if not isinstance(images, Mapping):
        raise TypeError(f"images must be a dict camera -> array, got {type(images).__name__}")
    missing = [c for c in cameras if c not in images]
    if missing:
        raise KeyError(f"missing camera(s) {missing}: the policy expects {list(cameras)}, got {sorted(images)}")
    out: dict[str, torch.Tensor] = {}
    lead = None
    for cam in cameras:
        x = as_tensor(images[cam], f"images[{cam!r}]")
        want = 5 if batched else 3
        layout = "(B, To, H, W, 3)" if batched else "(H, W, 3)"
        if x.ndim != want or x.shape[-1] != 3:
            hint = " (channel-first? the policy expects channel-last)" if x.ndim == want and x.shape[-3] == 3 else ""
            raise ValueError(f"images[{cam!r}] must have shape {layout} with 3 RGB channels, got "
                             f"{tuple(x.shape)}{hint}")
        if x.dtype != torch.uint8 and not x.is_floating_point():
            raise TypeError(f"images[{cam!r}] must be uint8 or float in [0, 1], got {x.dtype}")
        if x.is_floating_point():
            check_finite(x, f"images[{cam!r}]")
            if x.numel() and float(x.max()) > 1.5:
                raise ValueError(f"images[{cam!r}] is float with values up to {float(x.max()):.1f}: float images "
                                 f"must be in [0, 1] (pass uint8 for 0..255)")
        if batched:
            if n_frames is not None and x.shape[1] != n_frames:
                raise ValueError(f"images[{cam!r}] has {x.shape[1]} frames, the policy needs n_obs_steps={n_frames}")
            if lead is None:
                lead = tuple(x.shape[:2])
            elif tuple(x.shape[:2]) != lead:
                raise ValueError(f"cameras disagree on (B, To): {cam!r} has {tuple(x.shape[:2])}, expected {lead}")
        out[cam] = x
    return out


def check_proprio(proprio: Any, dim: int, lead: tuple[int, ...], what: str = "proprio") -> torch.Tensor | None:
    """Validate proprioception of shape ``(*lead, dim)``; None when the policy uses none."""
    if dim == 0:
        return None
    if proprio is None:
        raise ValueError(f"{what} is required: the policy was configured with proprio_dim={dim}")
    x = as_tensor(proprio, what).float()
    if tuple(x.shape) != (*lead, dim):
        raise ValueError(f"{what} must have shape {(*lead, dim)}, got {tuple(x.shape)}")
    check_finite(x, what)
    return x


def check_actions(actions: Any, horizon: int, action_dim: int) -> torch.Tensor:
    x = as_tensor(actions, "actions").float()
    if x.ndim != 3 or x.shape[1:] != (horizon, action_dim):
        raise ValueError(f"actions must have shape (B, {horizon}, {action_dim}), got {tuple(x.shape)}")
    check_finite(x, "actions")
    return x
