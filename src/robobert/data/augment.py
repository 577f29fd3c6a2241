"""The augmentations (the paper's four and the authors' stage-1 geometry), applied to whole batches on the
training device (pure torch).

- salt-and-pepper noise: ``1 - snr`` of a window's pixels become black or white (half each), for a
  sample with probability ``prob`` (pixels drawn independently per frame and camera);
- affine translation: an integer pixel shift of up to ``amplitude`` x the image size, one per sample
  and camera, the same for every frame of the window;
- random resized crop (the authors' stage 1): a square crop of area fraction ``U(scale, 1)`` at a
  random place, resized back (bilinear), for each frame and camera with probability ``prob``;
- rotation (the authors' stage 1 of ABCD): an angle ``U(-deg, deg)`` about the centre,
  nearest-neighbour, black outside, for each frame and camera with probability ``prob``;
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

import math

import numpy as np
import torch
import torch.nn.functional as F

from robobert.data.config import AugmentConfig


def _rand(shape: tuple[int, ...], generator: torch.Generator | None, device: torch.device) -> torch.Tensor:
    """Uniform [0, 1) draws of ``shape`` on ``device`` (drawn on the generator's device if given)."""
    if generator is None:
        return torch.rand(shape, device=device)
    return torch.rand(shape, generator=generator, device=generator.device).to(device)


def to_float_images(x: torch.Tensor) -> torch.Tensor:
    """``(B, To, H, W, 3)`` uint8 [0, 255] or float -> float32 [0, 1], a new tensor.

    The result has the same shape, stored channel-planar (it is a ``movedim`` view of a contiguous
    ``(B, To, 3, H, W)`` tensor), so per-channel arithmetic runs on contiguous memory and a policy
    that permutes to channels-first gets a contiguous tensor for free.
    """
    if x.dtype != torch.uint8 and not x.is_floating_point():
        raise TypeError(f"images must be uint8 or float, got {x.dtype}")
    planar = torch.empty(x.movedim(-1, -3).shape, dtype=torch.float32, device=x.device)
    planar.copy_(x.movedim(-1, -3))
    if x.dtype == torch.uint8:
        planar.div_(255.0)
    return planar.movedim(-3, -1)


def _planes(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The R, G, B planes of channel-last ``x`` (views)."""
    p = x.movedim(-1, -3)
    return p[..., 0, :, :], p[..., 1, :, :], p[..., 2, :, :]


def _new_like(x: torch.Tensor) -> torch.Tensor:
    """An uninitialised channel-planar tensor of ``x``'s channel-last shape (see to_float_images)."""
    return torch.empty(x.movedim(-1, -3).shape, dtype=x.dtype, device=x.device).movedim(-3, -1)


def salt_and_pepper(x: torch.Tensor, snr: float, apply: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Impulse noise on ``x`` ``(B, To, H, W, 3)`` float in [0, 1] (a new tensor).

    ``apply`` ``(B,)`` bool selects the corrupted samples; ``u`` ``(B, To, H, W)`` uniform draws:
    pixels with ``u < (1-snr)/2`` become 0 (pepper), ``u >= 1 - (1-snr)/2`` become 1 (salt), all
    channels alike.
    """
    half = (1.0 - snr) / 2.0
    u = u.unsqueeze(-3)  # (B, To, 1, H, W): one draw per pixel, shared by its channels
    sel = apply.view(-1, 1, 1, 1, 1)
    salt = ((u >= 1.0 - half) & sel).to(x.dtype)
    keep = 1.0 - salt - ((u < half) & sel).to(x.dtype)
    out = _new_like(x)
    # x * keep + salt: exact (x*1+0, x*0+1, x*0+0); torch.where / masked_fill are slow on CPU here
    torch.addcmul(salt, x.movedim(-1, -3), keep, out=out.movedim(-1, -3))
    return out


def translate(x: torch.Tensor, shift: torch.Tensor, padding: str = "zeros") -> torch.Tensor:
    """Shift each sample's frames by integer pixels: ``out[b, t, y, x] = x[b, t, y - dy, x - dx]``.

    ``x`` ``(B, To, H, W, C)``; ``shift`` ``(B, 2)`` long ``(dy, dx)``, the same for all ``To`` frames.
    Uncovered pixels are 0 (``"zeros"``) or copy the nearest edge (``"border"``).
    """
    if padding not in ("zeros", "border"):
        raise ValueError(f"padding must be 'zeros' or 'border', got {padding!r}")
    h, w = x.shape[2:4]
    out = _new_like(x)
    out.zero_()
    for i, (dy, dx) in enumerate(shift.tolist()):
        dy, dx = max(-h, min(h, dy)), max(-w, min(w, dx))
        src = x[i, :, max(0, -dy):h - max(0, dy), max(0, -dx):w - max(0, dx)]
        out[i, :, max(0, dy):h - max(0, -dy), max(0, dx):w - max(0, -dx)] = src
        if padding == "border":
            if dy > 0:
                out[i, :, :dy] = out[i, :, dy:dy + 1]
            elif dy < 0:
                out[i, :, h + dy:] = out[i, :, h + dy - 1:h + dy]
            if dx > 0:
                out[i, :, :, :dx] = out[i, :, :, dx:dx + 1]
            elif dx < 0:
                out[i, :, :, w + dx:] = out[i, :, :, w + dx - 1:w + dx]
    return out


def warp(x: torch.Tensor, theta: torch.Tensor, apply: torch.Tensor, mode: str, padding: str = "zeros"
         ) -> torch.Tensor:
    """Resample the selected frames of ``x`` ``(B, To, H, W, 3)`` through affine maps (a new tensor).

    ``theta`` ``(B, To, 2, 3)`` maps output to input coordinates in ``affine_grid``'s normalised
    [-1, 1] frame; ``apply`` ``(B, To)`` bool selects the frames warped, the others are copied
    unchanged. ``mode`` is "bilinear" or "nearest"; pixels that map outside the image become 0
    (``padding="zeros"``) or copy the nearest edge pixel (``"border"``).
    """
    out = _new_like(x)
    planes, out_planes = x.movedim(-1, -3), out.movedim(-1, -3)  # (B, To, 3, H, W) views
    out_planes.copy_(planes)
    sel = apply.nonzero(as_tuple=True)
    if sel[0].numel():
        frames = planes[sel]  # (n, 3, H, W)
        grid = F.affine_grid(theta[sel].to(frames.dtype), list(frames.shape), align_corners=False)
        out_planes[sel] = F.grid_sample(frames, grid, mode=mode, padding_mode=padding, align_corners=False)
    return out


def crop_theta(area: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Affine maps of square crops: ``area`` ``(...)`` fraction of the image, ``u`` ``(..., 2)`` uniform
    place of the crop -> ``(..., 2, 3)``. The crop's side is ``sqrt(area)`` of each image side."""
    k = area.sqrt()
    centre = (u * 2.0 - 1.0) * (1.0 - k)[..., None]
    theta = torch.zeros(*area.shape, 2, 3, dtype=torch.float32, device=area.device)
    theta[..., 0, 0] = k
    theta[..., 1, 1] = k
    theta[..., :, 2] = centre
    return theta


def rotation_theta(degrees: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Affine maps of rotations about the image centre by ``degrees`` ``(...)`` -> ``(..., 2, 3)``,
    corrected for the aspect ratio (normalised coordinates scale rows and columns differently)."""
    a = degrees * (math.pi / 180.0)
    c, s = a.cos(), a.sin()
    theta = torch.zeros(*degrees.shape, 2, 3, dtype=torch.float32, device=degrees.device)
    theta[..., 0, 0] = c
    theta[..., 0, 1] = -s * height / width
    theta[..., 1, 0] = s * width / height
    theta[..., 1, 1] = c
    return theta


def rgb_to_hsv(rgb: torch.Tensor) -> torch.Tensor:
    """``(..., 3)`` RGB in [0, 1] -> HSV in [0, 1] (hue as a fraction of the circle)."""
    r, g, b = rgb.unbind(-1)
    v = torch.maximum(torch.maximum(r, g), b)
    d = v - torch.minimum(torch.minimum(r, g), b)
    h = _hue6(r, g, b, v, d) / 6.0
    s = d / v.clamp_min(1e-12)
    return torch.stack([torch.where(d > 0, h, torch.zeros_like(h)), s, v], -1)


def _hue6(r: torch.Tensor, g: torch.Tensor, b: torch.Tensor, v: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    """Hue in [0, 6) of the hexcone model, from the channels, their max ``v`` and range ``d``.

    The branch (which channel is the max, red first) is chosen with 0/1 weights and ``lerp``:
    ``torch.where`` is several times slower than arithmetic on CPU.
    """
    is_r = (v == r).to(r.dtype)
    is_g = (v == g).to(r.dtype)
    num = torch.lerp(torch.lerp(r - g + 4.0 * d, b - r + 2.0 * d, is_g), g - b, is_r)
    h6 = num.div_(d.clamp_min(1e-12))
    return h6.sub_(6.0 * torch.floor(h6 / 6.0))


def _hsv_to_rgb_planes(h6: torch.Tensor, s: torch.Tensor, v: torch.Tensor,
                       out: tuple[torch.Tensor, torch.Tensor, torch.Tensor]) -> None:
    """RGB planes ``v (1 - s) + v s pure(h)`` into ``out``; ``h6`` in [0, 6), ``s``, ``v`` in [0, 1].

    ``pure`` is the fully saturated colour of the hue: red ``clamp(|h6-3|-1)``, green
    ``clamp(2-|h6-2|)``, blue ``clamp(2-|h6-4|)`` (each clamped to [0, 1]).
    """
    vs = v * s
    base = v - vs
    torch.addcmul(base, vs, (h6 - 3.0).abs_().sub_(1.0).clamp_(0.0, 1.0), out=out[0])
    torch.addcmul(base, vs, (h6 - 2.0).abs_().neg_().add_(2.0).clamp_(0.0, 1.0), out=out[1])
    torch.addcmul(base, vs, (h6 - 4.0).abs_().neg_().add_(2.0).clamp_(0.0, 1.0), out=out[2])


def hsv_to_rgb(hsv: torch.Tensor) -> torch.Tensor:
    """``(..., 3)`` HSV in [0, 1] -> RGB in [0, 1]."""
    h, s, v = hsv.unbind(-1)
    out = torch.empty_like(hsv)
    h6 = h * 6.0
    h6.sub_(6.0 * torch.floor(h6 / 6.0))
    _hsv_to_rgb_planes(h6, s, v, out.unbind(-1))
    return out


def hsv_jitter(x: torch.Tensor, hue: torch.Tensor, sat: torch.Tensor, val: torch.Tensor) -> torch.Tensor:
    """Colour jitter of ``x`` ``(B, To, H, W, 3)`` in [0, 1] with per-sample ``(B,)`` parameters.

    Hue is shifted by ``hue`` (fraction of the circle, wrapped), saturation and value are multiplied
    by ``sat`` and ``val`` and clipped to [0, 1]; the result stays in [0, 1] (a new tensor).
    """
    shape = (-1,) + (1,) * (x.dim() - 2)
    r, g, b = _planes(x)
    v = torch.maximum(torch.maximum(r, g), b)
    d = v - torch.minimum(torch.minimum(r, g), b)
    h6 = _hue6(r, g, b, v, d).add_(6.0 * hue.view(shape))
    h6.sub_(6.0 * torch.floor(h6 / 6.0))
    s_new = d.div_(v.clamp_min(1e-12)).mul_(sat.view(shape)).clamp_(0.0, 1.0)
    v_new = v.mul_(val.view(shape)).clamp_(0.0, 1.0)
    out = _new_like(x)
    _hsv_to_rgb_planes(h6, s_new, v_new, _planes(out))
    return out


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

        Order: translation, resized crop, rotation, colour jitter, salt-and-pepper (so impulses stay
        pure black/white).
        Other keys are passed through untouched. For object labels that must follow the pixels, a
        translation records its shifts as ``translate_shift`` {camera: ``(B, 2)`` long ``(dy, dx)``} and a
        resized crop or rotation the frames it warped as ``warped`` {camera: ``(B, To)`` bool}.
        """
        cfg = self.cfg
        images = {c: to_float_images(x) for c, x in batch["images"].items()}
        if not images:
            raise ValueError("batch['images'] is empty")
        first = next(iter(images.values()))
        if first.dim() != 5 or first.shape[-1] != 3:
            raise ValueError(f"images must be (B, To, H, W, 3), got {tuple(first.shape)}")
        bsz, dev = first.shape[0], first.device
        shifts = {}
        if cfg.translate and cfg.translate_amplitude > 0:
            for c, x in images.items():
                h, w = x.shape[2:4]
                u = _rand((bsz, 2), generator, dev) * 2.0 - 1.0
                size = torch.tensor([h, w], device=dev, dtype=torch.float32)
                shift = torch.round(u * cfg.translate_amplitude * size).long()
                images[c] = translate(x, shift, cfg.translate_padding)
                shifts[c] = shift
        warped = {}
        if cfg.resized_crop and cfg.resized_crop_scale < 1.0:
            for c, x in images.items():
                lead = tuple(x.shape[:2])
                apply = _rand(lead, generator, dev) < cfg.resized_crop_prob
                warped[c] = apply
                area = cfg.resized_crop_scale + (1.0 - cfg.resized_crop_scale) * _rand(lead, generator, dev)
                images[c] = warp(x, crop_theta(area, _rand(lead + (2,), generator, dev)), apply, "bilinear", "border")
        if cfg.rotate and cfg.rotate_degrees > 0:
            for c, x in images.items():
                lead = tuple(x.shape[:2])
                apply = _rand(lead, generator, dev) < cfg.rotate_prob
                warped[c] = warped[c] | apply if c in warped else apply
                degrees = (_rand(lead, generator, dev) * 2.0 - 1.0) * cfg.rotate_degrees
                images[c] = warp(x, rotation_theta(degrees, x.shape[2], x.shape[3]), apply, "nearest")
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
        if shifts:
            out["translate_shift"] = shifts  # {camera: (B, 2) (dy, dx)}: object labels move with the pixels
        if warped:
            out["warped"] = warped  # {camera: (B, To) bool}: frames whose object labels no longer hold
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
            return x[perm].lerp_(x, lam)  # lam * x + (1 - lam) * x[perm]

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
