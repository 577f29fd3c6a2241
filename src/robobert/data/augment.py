"""The paper's four augmentations, applied to whole batches on the training device (pure torch).

- salt-and-pepper noise: ``1 - snr`` of a window's pixels become black or white (half each), for a
  sample with probability ``prob`` (pixels drawn independently per frame and camera);
- affine translation: an integer pixel shift of up to ``amplitude`` x the image size, one per sample
  and camera, the same for every frame of the window;
- HSV colour jitter: one (hue shift, saturation gain, value gain) per sample, the same for every
  frame and camera;
- robotic mixup: one ``lam ~ Beta(alpha, alpha)`` per batch and a permuted partner;
  ``x = lam * x + (1 - lam) * x[perm]`` for images, language embeddings, actions (and proprio),
  masks OR-ed, ``batch["mixup_lambda"]`` / ``batch["mixup_perm"]`` recorded.

Images are ``(B, To, H, W, 3)`` per camera, uint8 or float in [0, 1]; the augmenter returns float32
in [0, 1]. ``generator`` (a ``torch.Generator``) makes every draw reproducible; its device may
differ from the batch's.
"""

from __future__ import annotations

import numpy as np
import torch

from robobert.data.config import AugmentConfig


def _rand(shape: tuple[int, ...], generator: torch.Generator | None, device: torch.device) -> torch.Tensor:
    """Uniform [0, 1) draws of ``shape`` on ``device`` (drawn on the generator's device if given)."""
    if generator is None:
        return torch.rand(shape, device=device)
    return torch.rand(shape, generator=generator, device=generator.device).to(device)


def to_float_images(x: torch.Tensor) -> torch.Tensor:
    """``uint8`` [0, 255] -> ``float32`` [0, 1]; float input is returned as float32 unchanged."""
    if x.dtype == torch.uint8:
        return x.to(torch.float32) / 255.0
    if not x.is_floating_point():
        raise TypeError(f"images must be uint8 or float, got {x.dtype}")
    return x.to(torch.float32)


def salt_and_pepper(x: torch.Tensor, snr: float, apply: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Impulse noise on ``x`` ``(B, To, H, W, C)`` float in [0, 1].

    ``apply`` ``(B,)`` bool selects the corrupted samples; ``u`` ``(B, To, H, W)`` uniform draws:
    pixels with ``u < (1-snr)/2`` become 0 (pepper), ``u >= 1 - (1-snr)/2`` become 1 (salt), all
    channels alike.
    """
    half = (1.0 - snr) / 2.0
    sel = apply.view(-1, 1, 1, 1)
    pepper = ((u < half) & sel).unsqueeze(-1)
    salt = ((u >= 1.0 - half) & sel).unsqueeze(-1)
    return torch.where(pepper, torch.zeros_like(x), torch.where(salt, torch.ones_like(x), x))


def translate(x: torch.Tensor, shift: torch.Tensor, padding: str = "zeros") -> torch.Tensor:
    """Shift each sample's frames by integer pixels: ``out[b, t, y, x] = x[b, t, y - dy, x - dx]``.

    ``x`` ``(B, To, H, W, C)``; ``shift`` ``(B, 2)`` long ``(dy, dx)``, the same for all ``To`` frames.
    Uncovered pixels are 0 (``"zeros"``) or copy the nearest edge (``"border"``).
    """
    b, to, h, w, _ = x.shape
    ys = torch.arange(h, device=x.device).view(1, h) - shift[:, :1]  # (B, H)
    xs = torch.arange(w, device=x.device).view(1, w) - shift[:, 1:]  # (B, W)
    bi = torch.arange(b, device=x.device).view(b, 1, 1, 1)
    ti = torch.arange(to, device=x.device).view(1, to, 1, 1)
    out = x[bi, ti, ys.clamp(0, h - 1).view(b, 1, h, 1), xs.clamp(0, w - 1).view(b, 1, 1, w)]
    if padding == "zeros":
        valid = ((ys >= 0) & (ys < h)).view(b, 1, h, 1) & ((xs >= 0) & (xs < w)).view(b, 1, 1, w)
        out = out * valid.unsqueeze(-1).to(out.dtype)
    elif padding != "border":
        raise ValueError(f"padding must be 'zeros' or 'border', got {padding!r}")
    return out


def rgb_to_hsv(rgb: torch.Tensor) -> torch.Tensor:
    """``(..., 3)`` RGB in [0, 1] -> HSV in [0, 1] (hue as a fraction of the circle)."""
    r, g, b = rgb.unbind(-1)
    maxc, _ = rgb.max(-1)
    minc, _ = rgb.min(-1)
    delta = maxc - minc
    safe = torch.where(delta > 0, delta, torch.ones_like(delta))
    h = torch.where(maxc == r, torch.remainder((g - b) / safe, 6.0),
                    torch.where(maxc == g, (b - r) / safe + 2.0, (r - g) / safe + 4.0)) / 6.0
    h = torch.where(delta > 0, h, torch.zeros_like(h))
    s = torch.where(maxc > 0, delta / torch.where(maxc > 0, maxc, torch.ones_like(maxc)), torch.zeros_like(maxc))
    return torch.stack([h, s, maxc], -1)


def hsv_to_rgb(hsv: torch.Tensor) -> torch.Tensor:
    """``(..., 3)`` HSV in [0, 1] -> RGB in [0, 1]."""
    h, s, v = hsv.unbind(-1)
    n = torch.tensor([5.0, 3.0, 1.0], device=hsv.device, dtype=hsv.dtype)
    k = torch.remainder(n + h.unsqueeze(-1) * 6.0, 6.0)
    return v.unsqueeze(-1) - (v * s).unsqueeze(-1) * torch.clamp(torch.minimum(k, 4.0 - k), 0.0, 1.0)


def hsv_jitter(x: torch.Tensor, hue: torch.Tensor, sat: torch.Tensor, val: torch.Tensor) -> torch.Tensor:
    """Colour jitter of ``x`` ``(B, ..., 3)`` in [0, 1] with per-sample ``(B,)`` parameters.

    Hue is shifted by ``hue`` (fraction of the circle, wrapped), saturation and value are multiplied
    by ``sat`` and ``val`` and clipped to [0, 1]; the result stays in [0, 1].
    """
    shape = (-1,) + (1,) * (x.dim() - 2)
    hsv = rgb_to_hsv(x)
    h = torch.remainder(hsv[..., 0] + hue.view(shape), 1.0)
    s = (hsv[..., 1] * sat.view(shape)).clamp(0.0, 1.0)
    v = (hsv[..., 2] * val.view(shape)).clamp(0.0, 1.0)
    return hsv_to_rgb(torch.stack([h, s, v], -1)).clamp(0.0, 1.0)


def sample_beta(alpha: float, generator: torch.Generator | None = None) -> float:
    """One draw of ``Beta(alpha, alpha)``, reproducible through ``generator``."""
    dev = generator.device if generator is not None else "cpu"
    seed = int(torch.randint(0, 2**62, (1,), generator=generator, device=dev).item())
    return float(np.random.default_rng(seed).beta(alpha, alpha))


class Augmenter:
    """Batched augmentations of the training batch (docs/contracts.md), configured by ``AugmentConfig``."""

    def __init__(self, cfg: AugmentConfig | None = None) -> None:
        self.cfg = cfg or AugmentConfig()

    def images(self, batch: dict, generator: torch.Generator | None = None) -> dict:
        """A new batch whose ``images`` are float32 in [0, 1], translated, jittered and noised.

        Order: translation, colour jitter, salt-and-pepper (so impulses stay pure black/white).
        Other keys are passed through untouched.
        """
        cfg = self.cfg
        images = {c: to_float_images(x) for c, x in batch["images"].items()}
        if not images:
            raise ValueError("batch['images'] is empty")
        first = next(iter(images.values()))
        if first.dim() != 5 or first.shape[-1] != 3:
            raise ValueError(f"images must be (B, To, H, W, 3), got {tuple(first.shape)}")
        bsz, dev = first.shape[0], first.device
        if cfg.translate and cfg.translate_amplitude > 0:
            for c, x in images.items():
                h, w = x.shape[2:4]
                u = _rand((bsz, 2), generator, dev) * 2.0 - 1.0
                size = torch.tensor([h, w], device=dev, dtype=torch.float32)
                shift = torch.round(u * cfg.translate_amplitude * size).long()
                images[c] = translate(x, shift, cfg.translate_padding)
        if cfg.color_jitter:
            u = _rand((bsz, 3), generator, dev) * 2.0 - 1.0
            hue, sat, val = u[:, 0] * cfg.jitter_hue, 1.0 + u[:, 1] * cfg.jitter_saturation, \
                1.0 + u[:, 2] * cfg.jitter_value
            images = {c: hsv_jitter(x, hue, sat, val) for c, x in images.items()}
        if cfg.salt_pepper and cfg.salt_pepper_snr < 1.0:
            apply = _rand((bsz,), generator, dev) < cfg.salt_pepper_prob
            for c, x in images.items():
                u = _rand(tuple(x.shape[:4]), generator, dev)
                images[c] = salt_and_pepper(x, cfg.salt_pepper_snr, apply, u)
        out = dict(batch)
        out["images"] = images
        return out

    def mixup(self, batch: dict, generator: torch.Generator | None = None) -> dict:
        """Robotic mixup: one ``lam ~ Beta(alpha, alpha)``, partner ``perm`` (a random permutation).

        Returns a new batch with ``images`` (float), ``lang_emb`` (when present), ``actions`` and
        ``proprio`` (when ``mixup_proprio``) replaced by ``lam * x + (1 - lam) * x[perm]``;
        ``lang_mask`` and ``action_is_pad`` OR-ed with their partner's; ``mixup_lambda`` (0-d float
        tensor) and ``mixup_perm`` ``(B,)`` recorded. Disabled: the batch is returned unchanged.
        """
        if not self.cfg.mixup:
            return batch
        actions = batch["actions"]
        bsz, dev = actions.shape[0], actions.device
        lam = sample_beta(self.cfg.mixup_alpha, generator)
        gdev = generator.device if generator is not None else dev
        perm = torch.randperm(bsz, generator=generator, device=gdev).to(dev)

        def mix(x: torch.Tensor) -> torch.Tensor:
            return lam * x + (1.0 - lam) * x[perm]

        out = dict(batch)
        out["images"] = {c: mix(to_float_images(x)) for c, x in batch["images"].items()}
        out["actions"] = mix(actions.to(torch.float32))
        if "action_is_pad" in batch:
            out["action_is_pad"] = batch["action_is_pad"] | batch["action_is_pad"][perm]
        if "lang_emb" in batch:
            out["lang_emb"] = mix(batch["lang_emb"])
            if "lang_mask" in batch:
                out["lang_mask"] = batch["lang_mask"] | batch["lang_mask"][perm]
        if self.cfg.mixup_proprio and "proprio" in batch:
            out["proprio"] = mix(batch["proprio"].to(torch.float32))
        out["mixup_lambda"] = torch.tensor(lam, dtype=torch.float32, device=dev)
        out["mixup_perm"] = perm
        return out

    def __call__(self, batch: dict, generator: torch.Generator | None = None) -> dict:
        """``images`` then ``mixup`` (for batches that already carry ``lang_emb``)."""
        return self.mixup(self.images(batch, generator), generator)
