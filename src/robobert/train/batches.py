"""From a collated batch to a loss: device transfer, augmentation, language encoding, mixup.

:class:`TrainStep` wraps the policy so that everything that touches trainable parameters
(``encode_instructions``, ``loss``) runs inside one ``forward`` call: under DDP that call goes
through the DistributedDataParallel wrapper, so gradient synchronisation sees all of it. The order
is the one in docs/contracts.md::

    batch = augmenter.images(batch)
    batch["lang_emb"], batch["lang_mask"] = policy.encode_instructions(batch["instruction"])
    batch = augmenter.mixup(batch)
    loss, logs = policy.loss(batch)
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn


def to_device(batch: Any, device: torch.device) -> Any:
    """Move every tensor of a (nested dict / list) batch to ``device``; strings stay as they are."""
    if torch.is_tensor(batch):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, dict):
        return {k: to_device(v, device) for k, v in batch.items()}
    if isinstance(batch, tuple):
        return tuple(to_device(v, device) for v in batch)
    if isinstance(batch, list) and batch and torch.is_tensor(batch[0]):
        return [to_device(v, device) for v in batch]
    return batch


def check_batch(batch: dict[str, Any], cameras: list[str] | tuple[str, ...]) -> None:
    """Raise ValueError naming the problem when a batch misses a key/camera or holds NaN actions."""
    for key in ("images", "actions", "action_is_pad", "instruction"):
        if key not in batch:
            raise ValueError(f"training batch has no {key!r} (keys: {sorted(batch)}); see docs/contracts.md")
    missing = [c for c in cameras if c not in batch["images"]]
    if missing:
        raise ValueError(f"training batch lacks camera(s) {missing}; it has {sorted(batch['images'])}")
    actions = batch["actions"]
    if actions.dim() != 3:
        raise ValueError(f"batch['actions'] must be (B, T, A), got shape {tuple(actions.shape)}")
    if not torch.isfinite(actions).all():
        raise ValueError("batch['actions'] holds NaN or inf values: the dataset is corrupt")


class TrainStep(nn.Module):
    """``forward(batch) -> (loss, logs)`` for one micro-batch, on the device the batch is on.

    ``augmenter`` (``robobert.data.Augmenter``) may be None (no augmentation); its random draws come
    from ``generator`` (a ``torch.Generator`` the checkpoint saves). Images arrive ``(B, To, H, W, 3)``
    uint8 and leave the augmenter ``float32`` in [0, 1]; ``lang_emb`` is ``(B, L, D)``, ``lang_mask``
    ``(B, L)``.
    """

    def __init__(self, policy: nn.Module, augmenter: Any | None = None,
                 generator: torch.Generator | None = None):
        super().__init__()
        self.policy = policy
        self.augmenter = augmenter
        self.generator = generator

    def forward(self, batch: dict[str, Any], grounding_weight: float = 0.0, action_loss: bool = True,
                frames: dict[str, Any] | None = None, condition_dropout: float = 0.0, diffusion_samples: int = 1,
                proprio_dropout: float = 0.0, instructions: tuple[list[str], torch.Tensor] | None = None,
                instruction_weight: float = 0.0, instruction_temperature: float = 0.1
                ) -> tuple[torch.Tensor, dict[str, float]]:
        """``frames``: a batch of labelled still frames (:meth:`robobert.data.grounding_frames.GroundingFrames.batch`)
        whose grounding loss, times ``grounding_weight``, is added (augmented like the images, never mixed);
        ``condition_dropout``, ``diffusion_samples``, ``proprio_dropout``: :meth:`RoboBERTPolicy.loss`'s;
        ``instructions`` (sentences, task ids (N,)): their instruction contrast, times ``instruction_weight``, is
        added (:meth:`RoboBERTPolicy.instruction_contrast_loss`)."""
        loss, logs = self._losses(batch, grounding_weight, action_loss, frames, condition_dropout, diffusion_samples,
                                  proprio_dropout)
        if instructions is not None and instruction_weight > 0:
            c = self.policy.instruction_contrast_loss(*instructions, temperature=instruction_temperature)
            logs = dict(logs, instruction=float(c.detach()))
            loss = loss + instruction_weight * c
            logs["loss"] = float(loss.detach())
        return loss, logs

    def _losses(self, batch: dict[str, Any], grounding_weight: float, action_loss: bool,
                frames: dict[str, Any] | None, condition_dropout: float, diffusion_samples: int,
                proprio_dropout: float) -> tuple[torch.Tensor, dict[str, float]]:
        if self.augmenter is not None:
            batch = self.augmenter.images(batch, self.generator)
        batch = dict(batch)
        batch["lang_emb"], batch["lang_mask"] = self.policy.encode_instructions(list(batch["instruction"]))
        if self.augmenter is not None:
            batch = self.augmenter.mixup(batch, self.generator)
        extra = {k: v for k, v in (("condition_dropout", condition_dropout), ("proprio_dropout", proprio_dropout))
                 if v}
        if diffusion_samples != 1:
            extra["diffusion_samples"] = diffusion_samples
        if grounding_weight == 0 and action_loss and not extra:
            return self.policy.loss(batch)  # the plain contract: any policy with loss(batch)
        loss, logs = self.policy.loss(batch, grounding_weight=grounding_weight, action_loss=action_loss, **extra)
        if frames is not None and grounding_weight > 0:
            if self.augmenter is not None:
                frames = self.augmenter.images(frames, self.generator)
            g = self.policy.frames_grounding_loss(frames)
            logs["grounding_frames"] = float(g.detach())
            loss = loss + grounding_weight * g
            logs["loss"] = float(loss.detach())
        return loss, logs
