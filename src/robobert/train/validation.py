"""Validation on held-out episodes: the diffusion loss and the MSE of sampled action chunks.

Runs on the (EMA) policy in eval mode without augmentation, with its own fixed random stream, and
leaves the global RNG states untouched, so validating does not change what training does next.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import torch

from robobert.train.batches import to_device


@torch.no_grad()
def validate(policy: Any, batches: Iterable[dict[str, Any]], *, device: torch.device, seed: int = 0,
             max_batches: int | None = None) -> dict[str, float]:
    """Mean held-out metrics over up to ``max_batches`` batches.

    Returns ``{"val/diffusion_loss", "val/action_mse", "val/batches"}``: the loss of ``policy.loss``
    (noise and timesteps drawn from the global RNG seeded with ``seed`` inside a forked RNG scope)
    and the mean squared error of ``policy.predict_chunk`` (sampled with a generator seeded with
    ``seed``) against the demonstrated raw actions ``(B, T, A)``, over the non-padded steps.
    An empty iterable gives ``{}``.
    """
    was_training = policy.training
    policy.eval()
    devices = [device.index or 0] if device.type == "cuda" else []
    loss_sum = mse_sum = 0.0
    n_batches = 0
    n_steps = 0
    with torch.random.fork_rng(devices=devices):
        torch.manual_seed(seed)
        gen = torch.Generator(device=device).manual_seed(seed)
        for i, batch in enumerate(batches):
            if max_batches is not None and i >= max_batches:
                break
            batch = to_device(batch, device)
            loss, _ = policy.loss(batch)
            loss_sum += float(loss)
            pred = policy.predict_chunk(batch["images"], list(batch["instruction"]),
                                        proprio=batch.get("proprio"), generator=gen).float()
            target = batch["actions"].float()
            valid = ~batch["action_is_pad"].to(torch.bool)                     # (B, T)
            sq = ((pred - target) ** 2).mean(dim=-1)                            # (B, T)
            mse_sum += float(sq[valid].sum())
            n_steps += int(valid.sum())
            n_batches += 1
    policy.train(was_training)
    if n_batches == 0:
        return {}
    return {
        "val/diffusion_loss": loss_sum / n_batches,
        "val/action_mse": mse_sum / max(1, n_steps),
        "val/batches": float(n_batches),
    }
