"""Vision encoders producing patch tokens, shared by all cameras, and batched image preprocessing.

Two backbones behind one interface (``forward(pixels (N, 3, H, W)) -> tokens (N, n_tokens, dim)``,
``dim``, ``num_blocks``, ``freeze_leading(n)``):

- :class:`ClipPatchEncoder`: a ``transformers`` ``CLIPVisionModel``; the patch tokens of its last
  hidden state (no CLS token, no projection), position embeddings interpolated for any input size;
  with ``VisionConfig.post_layernorm`` the ViT's final LayerNorm is applied to them (as open_clip
  >= 2.23 does for the tokens it returns, the authors' path).
- :class:`ConvPatchEncoder`: a small from-scratch CNN for CPU presets; its final feature map's cells
  are the tokens, with fixed 2-D sine-cosine positions (any input size). With
  ``VisionConfig.language_film`` every block's output is modulated by the instruction,
  ``h * (1 + gamma(l)) + beta(l)`` (FiLM; ``forward(pixels, film=l)``, ``l`` of shape ``(N, film_dim)``),
  so the features can already single out what the instruction names; not part of the paper.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import nn

from robobert.policy.configuration import CLIP_MEAN, CLIP_STD, VisionConfig
from robobert.policy.hub import load_pretrained


class ImagePreprocessor(nn.Module):
    """Camera frames -> normalised pixels: ``(N, H, W, 3)`` uint8 or float in [0, 1] ->
    ``(N, 3, S, S)`` float32 (resized to S when given, antialiased bilinear), ``(x - mean) / std``."""

    def __init__(self, mean: tuple[float, float, float], std: tuple[float, float, float]):
        super().__init__()
        self.register_buffer("mean", torch.tensor(mean, dtype=torch.float32).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std, dtype=torch.float32).view(1, 3, 1, 1), persistent=False)

    def forward(self, frames: torch.Tensor, size: int | None) -> torch.Tensor:
        x = rearrange(frames.to(self.mean.device), "n h w c -> n c h w")
        # channels-first contiguous before the float arithmetic (on the channel-last view it is 2-3x slower
        # on a CPU); every step below works on a tensor made here, so it may run in place
        if x.dtype == torch.uint8:
            x = x.contiguous().float().div_(255.0)
        else:
            x = x.float().clamp(0.0, 1.0).contiguous()
        if size is not None and (x.shape[-2] != size or x.shape[-1] != size):
            antialias = size < max(x.shape[-2:])
            x = F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False, antialias=antialias)
        return x.sub_(self.mean).div_(self.std)


class ClipPatchEncoder(nn.Module):
    """CLIP ViT patch tokens: ``(N, 3, H, W) -> (N, (H//p)*(W//p), hidden)``.

    Blocks for freezing: the patch/position embeddings and pre-norm go with block 0. The post-norm
    goes with the last block when ``post_layernorm`` applies it to the tokens, and stage 1 freezes it
    (the authors train only the last transformer block there); otherwise it acts only on the unused
    CLS token and is always frozen. ``pretrained`` is ANDed with ``cfg.pretrained``; without it nothing
    is downloaded (a folder's ``config.json``, or ``cfg.vit`` overrides of ViT-B/32, with random weights).
    """

    def __init__(self, cfg: VisionConfig, pretrained: bool = True, arch: dict | None = None):
        super().__init__()
        from transformers import CLIPVisionConfig, CLIPVisionModel

        self.post_layernorm = bool(cfg.post_layernorm)
        if arch is not None:
            self.model = CLIPVisionModel(CLIPVisionConfig(**arch))
        elif pretrained and cfg.pretrained:
            self.model = load_pretrained(CLIPVisionModel.from_pretrained, cfg.model, "vision encoder",
                                         "--vision-model (policy.vision.model)")
        elif Path(cfg.model).is_dir():
            self.model = CLIPVisionModel(CLIPVisionConfig.from_pretrained(cfg.model))
        else:
            self.model = CLIPVisionModel(CLIPVisionConfig(**cfg.vit))  # defaults: ViT-B/32 at 224
        self.dim = int(self.model.config.hidden_size)
        self.patch_size = int(self.model.config.patch_size)

    conditioned = False  # the ViT's tokens never depend on the instruction

    @property
    def core(self) -> nn.Module:
        """The module holding embeddings, pre-norm, encoder and post-norm (layouts differ across versions)."""
        return getattr(self.model, "vision_model", self.model)

    @property
    def num_blocks(self) -> int:
        return len(self.core.encoder.layers)

    def architecture(self) -> dict:
        """The ``CLIPVisionConfig`` as a dict, saved beside checkpoints so loading needs no download."""
        return self.model.config.to_dict()

    def freeze_leading(self, n: int) -> None:
        """Freeze embeddings + pre-norm and transformer blocks ``0 .. n-1`` (n=0: all trainable)."""
        n = min(n, self.num_blocks)
        for p in self.parameters():
            p.requires_grad_(True)
        if n > 0:
            for mod in (self.core.embeddings, self.core.pre_layrnorm, *self.core.encoder.layers[:n]):
                mod.requires_grad_(False)
        if not self.post_layernorm or n > 0:
            self.core.post_layernorm.requires_grad_(False)

    def frozen_modules(self) -> list[nn.Module]:
        mods = [self.core.embeddings, self.core.pre_layrnorm, *self.core.encoder.layers, self.core.post_layernorm]
        return [m for m in mods if not any(p.requires_grad for p in m.parameters())]

    def forward(self, pixels: torch.Tensor, film: torch.Tensor | None = None) -> torch.Tensor:
        if film is not None:
            raise ValueError("this vision encoder is not language-conditioned: it takes no film vector")
        h, w = pixels.shape[-2:]
        if h < self.patch_size or w < self.patch_size:
            raise ValueError(f"image {h}x{w} is smaller than the ViT patch size {self.patch_size}")
        out = self.model(pixel_values=pixels, interpolate_pos_encoding=True).last_hidden_state[:, 1:]
        return self.core.post_layernorm(out) if self.post_layernorm else out


def sincos_2d(h: int, w: int, dim: int, device=None) -> torch.Tensor:
    """Fixed 2-D sine-cosine position codes, ``(h*w, dim)``; half the channels encode rows, half columns."""
    quarter = dim // 4
    freqs = torch.exp(-math.log(10000.0) * torch.arange(quarter, device=device) / max(quarter, 1))
    ys, xs = torch.meshgrid(torch.arange(h, device=device), torch.arange(w, device=device), indexing="ij")
    ang_y = ys.reshape(-1, 1).float() * freqs
    ang_x = xs.reshape(-1, 1).float() * freqs
    pe = torch.cat([ang_y.sin(), ang_y.cos(), ang_x.sin(), ang_x.cos()], dim=1)
    return F.pad(pe, (0, dim - pe.shape[1]))


class ConvPatchEncoder(nn.Module):
    """From-scratch CNN: ``(N, 3, H, W) -> (N, h * w, conv_dim)``; every block halves the grid (rounding up),
    a stride-4 first block (``conv_stem_stride=4``, 4x4 patches) quarters it (rounding down).

    ``film_dim``: width of the language vector that FiLM-conditions the blocks (``language_film``);
    its linear maps start at zero, so an untrained FiLM leaves the features unchanged."""

    def __init__(self, cfg: VisionConfig, film_dim: int | None = None):
        super().__init__()
        if cfg.language_film and not film_dim:
            raise ValueError("vision.language_film needs film_dim (the width of the language vector)")
        blocks = []
        c_in = 3
        for i, c_out in enumerate(cfg.conv_channels):
            if i == 0 and cfg.conv_stem_stride == 4:  # non-overlapping 4x4 patches: no full-resolution layer
                strided = nn.Conv2d(c_in, c_out, 4, stride=4)
            else:
                k = 5 if i == 0 else 3
                strided = nn.Conv2d(c_in, c_out, k, stride=2, padding=k // 2)
            blocks.append(nn.Sequential(
                strided,
                nn.GroupNorm(min(8, c_out), c_out),
                nn.GELU(),
                nn.Conv2d(c_out, c_out, 3, padding=1),
                nn.GroupNorm(min(8, c_out), c_out),
                nn.GELU(),
            ))
            c_in = c_out
        self.blocks = nn.ModuleList(blocks)
        self.film = None
        if cfg.language_film:
            self.film = nn.ModuleList(nn.Linear(film_dim, 2 * c) for c in cfg.conv_channels)
            for lin in self.film:
                nn.init.zeros_(lin.weight)
                nn.init.zeros_(lin.bias)
        self.out = nn.Conv2d(c_in, cfg.conv_dim, 1)
        self.dim = cfg.conv_dim

    @property
    def conditioned(self) -> bool:
        """True when the tokens depend on the instruction (``language_film``)."""
        return self.film is not None

    @property
    def num_blocks(self) -> int:
        return len(self.blocks)

    def architecture(self) -> None:
        return None

    def freeze_leading(self, n: int) -> None:
        for p in self.parameters():
            p.requires_grad_(True)
        for block in self.blocks[: min(n, self.num_blocks)]:
            block.requires_grad_(False)

    def frozen_modules(self) -> list[nn.Module]:
        return [b for b in self.blocks if not any(p.requires_grad for p in b.parameters())]

    def forward(self, pixels: torch.Tensor, film: torch.Tensor | None = None) -> torch.Tensor:
        """``pixels (N, 3, H, W)``, ``film (N, film_dim)`` (required iff ``language_film``) -> tokens."""
        if (film is None) == self.conditioned:
            raise ValueError("this conv encoder is FiLM-conditioned on the instruction: pass film=(N, film_dim)"
                             if self.conditioned else "this vision encoder is not language-conditioned "
                             "(vision.language_film is off): it takes no film vector")
        x = pixels
        for i, block in enumerate(self.blocks):
            x = block(x)
            if self.film is not None:
                gamma, beta = self.film[i](film).chunk(2, dim=-1)
                x = x * (1 + gamma[:, :, None, None]) + beta[:, :, None, None]
        x = self.out(x)
        h, w = x.shape[-2:]
        return rearrange(x, "n c h w -> n (h w) c") + sincos_2d(h, w, self.dim, x.device)


def build_vision_encoder(cfg: VisionConfig, pretrained: bool = True, arch: dict | None = None,
                         film_dim: int | None = None) -> nn.Module:
    """The configured backbone; ``arch`` (a saved ``CLIPVisionConfig`` dict) builds a ViT with no download;
    ``film_dim`` is the language vector's width for a FiLM-conditioned conv encoder."""
    if cfg.backbone == "clip":
        return ClipPatchEncoder(cfg, pretrained=pretrained, arch=arch)
    return ConvPatchEncoder(cfg, film_dim=film_dim)


def default_normalization(cfg: VisionConfig) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """(mean, std) for the backbone: CLIP's statistics for the ViT, 0.5/0.5 for the CNN, unless set."""
    if cfg.backbone == "clip":
        base_mean, base_std = CLIP_MEAN, CLIP_STD
    else:
        base_mean, base_std = (0.5, 0.5, 0.5), (0.5, 0.5, 0.5)
    return tuple(cfg.mean or base_mean), tuple(cfg.std or base_std)


def default_freeze_blocks(cfg: VisionConfig, num_blocks: int, pretrained_cnn: bool = False) -> int:
    """Leading blocks frozen in stage 1: ``freeze_blocks`` if set, else all but the last block of a pretrained
    encoder (the ViT; the CNN when it starts from grounding-pretrained weights, ``pretrained_cnn``), and none of
    a CNN learnt from scratch (freezing random weights would teach nothing)."""
    if cfg.freeze_blocks is not None:
        return min(cfg.freeze_blocks, num_blocks)
    return num_blocks - 1 if cfg.backbone == "clip" or pretrained_cnn else 0
