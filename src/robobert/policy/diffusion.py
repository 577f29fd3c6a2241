"""Denoising diffusion over normalised action chunks, with ``diffusers`` DDPM/DDIM schedulers.

Training: add scheduled Gaussian noise at a random step k and regress the noise (``prediction``
"epsilon") or the clean chunk ("sample"), masked where the chunk ran past its episode. Sampling: start from N(0, I) and denoise
for ``inference_steps`` steps; the schedulers clip the predicted clean sample to
``[-clip_sample_range, clip_sample_range]`` (normalised action space) when ``clip_sample``.
"""

from __future__ import annotations

import copy
from typing import Callable

import torch

from robobert.policy.configuration import DiffusionConfig

Denoiser = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]  # (noisy (B,T,A), steps (B,)) -> eps or x0


def _make(kind: str, cfg: DiffusionConfig):
    from diffusers import DDIMScheduler, DDPMScheduler

    kwargs = dict(num_train_timesteps=cfg.train_timesteps, beta_schedule=cfg.beta_schedule,
                  clip_sample=cfg.clip_sample, clip_sample_range=cfg.clip_sample_range,
                  prediction_type=cfg.prediction)
    return DDPMScheduler(**kwargs) if kind == "ddpm" else DDIMScheduler(**kwargs)


class ActionDiffusion:
    """Diffusion loss and sampling for ``(B, T, A)`` chunks in normalised action space; the denoiser
    predicts the noise or the clean chunk (``cfg.prediction``)."""

    def __init__(self, cfg: DiffusionConfig):
        self.cfg = cfg
        self.train_scheduler = _make("ddpm", cfg)
        self.sample_scheduler = _make(cfg.scheduler, cfg)

    def loss(self, denoise: Denoiser, actions: torch.Tensor, valid: torch.Tensor | None = None,
             samples: int = 1) -> torch.Tensor:
        """Mean squared error of the prediction (noise or clean chunk) over valid steps.
        actions (B, T, A), valid (B, T) bool or None. ``samples`` > 1 noises each chunk that many times
        (each copy with its own noise and diffusion step): ``denoise`` then gets ``(B * samples, T, A)``,
        the copies of a chunk next to each other (``repeat_interleave`` order)."""
        if samples < 1:
            raise ValueError(f"diffusion samples per chunk must be >= 1, got {samples}")
        if samples > 1:
            actions = actions.repeat_interleave(samples, dim=0)
            valid = None if valid is None else valid.repeat_interleave(samples, dim=0)
        b = actions.shape[0]
        noise = torch.randn_like(actions)
        steps = torch.randint(0, self.cfg.train_timesteps, (b,), device=actions.device)
        noisy = self.train_scheduler.add_noise(actions, noise, steps)
        target = noise if self.cfg.prediction == "epsilon" else actions
        err = (denoise(noisy, steps) - target).pow(2)
        if valid is None:
            return err.mean()
        weight = valid.to(err.dtype)[..., None].expand_as(err)
        return (err * weight).sum() / weight.sum().clamp_min(1.0)

    @torch.no_grad()
    def sample(self, denoise: Denoiser, shape: tuple[int, int, int], device: torch.device,
               generator: torch.Generator | None = None) -> torch.Tensor:
        """Denoise from pure noise; ``generator`` (any device) makes the result reproducible."""
        gen_device = generator.device if generator is not None else device
        x = torch.randn(shape, generator=generator, device=gen_device).to(device)
        sched = copy.copy(self.sample_scheduler)  # set_timesteps mutates it: one copy per call, thread-safe
        sched.set_timesteps(self.cfg.inference_steps, device=device)
        for t in sched.timesteps:
            eps = denoise(x, t.expand(shape[0]).to(device))
            x = sched.step(eps, t, x, generator=generator).prev_sample
        return x
