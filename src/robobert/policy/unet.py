"""ConditionalUnet1D: the CNN diffusion action head, conditioned by FiLM.

A 1-D U-Net over the action chunk's time axis. Every residual block modulates its features with a
per-channel scale and bias computed from the diffusion-step embedding and the global condition (the
fused observation). ``forward(sample (B, T, A), timestep (B,), cond (B, C)) -> (B, T, A)``, the
predicted noise or clean chunk.
T must be divisible by ``2 ** (len(down_dims) - 1)``.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import nn


class StepEmbedding(nn.Module):
    """Diffusion step ``(B,)`` -> ``(B, dim)``: sinusoidal code followed by a small MLP."""

    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim
        self.mlp = nn.Sequential(nn.Linear(dim, dim * 4), nn.Mish(), nn.Linear(dim * 4, dim))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=t.device) / max(half - 1, 1))
        ang = t.float()[:, None] * freqs[None]
        return self.mlp(torch.cat([ang.sin(), ang.cos()], dim=-1).to(self.mlp[0].weight.dtype))


def conv1d_as_matmul(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """Stride-1 'same' Conv1d as one matmul: ``(B, C_in, T)`` -> ``(B, C_out, T)``. Used for inference on
    CPU, where torch's batch-1 convolution takes its slow im2col path (2.7x slower than this matmul in
    fp32 for the paper UNet's 1024-channel convolutions) and bf16 matmuls are fast."""
    k = weight.shape[-1]
    b, c, t = x.shape
    cols = F.pad(x, (k // 2, k // 2)).unfold(2, k, 1)  # (B, C_in, T, k)
    cols = rearrange(cols, "b c t k -> (b t) (c k)")
    y = F.linear(cols, weight.reshape(weight.shape[0], -1), bias)
    return rearrange(y, "(b t) o -> b o t", b=b, t=t)


def matmul_convolutions(x: torch.Tensor) -> bool:
    """Whether :class:`ConvBlock` runs its convolution as :func:`conv1d_as_matmul` for ``x``: in bfloat16,
    and for CPU inference (no gradients; not while a graph is traced for export, where the exported
    runtime's own convolution is the faster one)."""
    return x.dtype == torch.bfloat16 or (x.device.type == "cpu" and not torch.is_grad_enabled()
                                         and not torch.jit.is_tracing())


class ConvBlock(nn.Module):
    """Conv1d -> GroupNorm -> Mish, length preserved. On CPU without gradients the convolution runs as a
    matmul (:func:`matmul_convolutions`); in bfloat16 the normalisation runs in float32."""

    def __init__(self, c_in: int, c_out: int, kernel: int, groups: int):
        super().__init__()
        self.net = nn.Sequential(nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2), nn.GroupNorm(groups, c_out),
                                 nn.Mish())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not matmul_convolutions(x):
            return self.net(x)
        conv, norm, act = self.net
        h = conv1d_as_matmul(x, conv.weight, conv.bias)
        if x.dtype != torch.bfloat16:
            return act(norm(h))
        h = h.float()
        h = F.group_norm(h, norm.num_groups, norm.weight.float(), norm.bias.float(), norm.eps)
        return F.mish(h).to(torch.bfloat16)


class FiLMResidualBlock(nn.Module):
    """Two conv blocks; between them ``h = scale * h + bias`` (FiLM), ``(scale, bias)`` a linear map of
    ``Mish(step_embedding ++ global_cond)``; 1x1 residual when widths differ.

    The linear map is kept as two parts, ``film_step`` (step embedding) and ``film_cond`` (global
    condition): the same function, but the condition part can be computed once per plan instead of once
    per denoising step (it holds most of the FiLM weights).
    """

    def __init__(self, c_in: int, c_out: int, step_dim: int, cond_dim: int, kernel: int, groups: int):
        super().__init__()
        self.block1 = ConvBlock(c_in, c_out, kernel, groups)
        self.block2 = ConvBlock(c_out, c_out, kernel, groups)
        self.film_step = nn.Linear(step_dim, 2 * c_out, bias=False)
        self.film_cond = nn.Linear(cond_dim, 2 * c_out)
        self.residual = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def cond_term(self, cond: torch.Tensor) -> torch.Tensor:
        """``(B, cond_dim)`` global condition -> its ``(B, 2 * c_out)`` share of the FiLM parameters."""
        return self.film_cond(F.mish(cond))

    def forward(self, x: torch.Tensor, step: torch.Tensor, cond_term: torch.Tensor) -> torch.Tensor:
        """x (B, c_in, T), step (B, step_dim) embedding, cond_term (B, 2 c_out) -> (B, c_out, T)."""
        h = self.block1(x)
        film = self.film_step(F.mish(step)) + cond_term
        scale, bias = rearrange(film, "b (two c) -> two b c 1", two=2)
        h = self.block2(scale * h + bias)
        return h + self.residual(x)


class ConditionalUnet1D(nn.Module):
    """Noise predictor over action chunks; see the module docstring for shapes."""

    def __init__(self, action_dim: int, global_cond_dim: int, down_dims: tuple[int, ...] = (256, 512, 1024),
                 kernel_size: int = 5, n_groups: int = 8, step_embed_dim: int = 256):
        super().__init__()
        self.step_embed = StepEmbedding(step_embed_dim)
        film = (step_embed_dim, global_cond_dim, kernel_size, n_groups)
        dims = [action_dim, *down_dims]
        pairs = list(zip(dims[:-1], dims[1:]))
        self.down = nn.ModuleList()
        for i, (c_in, c_out) in enumerate(pairs):
            last = i == len(pairs) - 1
            self.down.append(nn.ModuleList([
                FiLMResidualBlock(c_in, c_out, *film),
                FiLMResidualBlock(c_out, c_out, *film),
                nn.Conv1d(c_out, c_out, 3, stride=2, padding=1) if not last else nn.Identity(),
            ]))
        mid = down_dims[-1]
        self.mid = nn.ModuleList([FiLMResidualBlock(mid, mid, *film) for _ in range(2)])
        self.up = nn.ModuleList()
        for c_in, c_out in reversed(pairs[1:]):  # each up level undoes one down-sampling
            self.up.append(nn.ModuleList([
                FiLMResidualBlock(c_out * 2, c_in, *film),
                FiLMResidualBlock(c_in, c_in, *film),
                nn.ConvTranspose1d(c_in, c_in, 4, stride=2, padding=1),
            ]))
        self.final = nn.Sequential(ConvBlock(down_dims[0], down_dims[0], kernel_size, n_groups),
                                   nn.Conv1d(down_dims[0], action_dim, 1))

    def blocks(self) -> list[FiLMResidualBlock]:
        """Every FiLM block, in the order :meth:`forward` runs them."""
        out = []
        for res1, res2, _ in self.down:
            out += [res1, res2]
        out += list(self.mid)
        for res1, res2, _ in self.up:
            out += [res1, res2]
        return out

    def cond_terms(self, cond: torch.Tensor) -> list[torch.Tensor]:
        """Per-block FiLM share of the global condition ``(B, C)``; reuse across the denoising steps."""
        return [block.cond_term(cond) for block in self.blocks()]

    def forward(self, sample: torch.Tensor, timestep: torch.Tensor, cond: torch.Tensor | None = None,
                cond_terms: list[torch.Tensor] | None = None) -> torch.Tensor:
        """sample (B, T, A), timestep (B,) or scalar, cond (B, C) (or its precomputed ``cond_terms``)
        -> predicted noise (B, T, A)."""
        if cond_terms is None:
            cond_terms = self.cond_terms(cond)
        if timestep.ndim == 0:
            timestep = timestep.expand(sample.shape[0])
        step = self.step_embed(timestep.to(sample.device))
        terms = iter(cond_terms)
        x = rearrange(sample, "b t a -> b a t")
        skips = []
        for res1, res2, downsample in self.down:
            x = res1(x, step, next(terms))
            x = res2(x, step, next(terms))
            skips.append(x)
            x = downsample(x)
        for block in self.mid:
            x = block(x, step, next(terms))
        for res1, res2, upsample in self.up:
            x = torch.cat([x, skips.pop()], dim=1)
            x = res1(x, step, next(terms))
            x = upsample(res2(x, step, next(terms)))
        return rearrange(self.final(x), "b a t -> b t a")
