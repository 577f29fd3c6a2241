"""Spatial keypoints: a soft-argmax readout of where things are in each camera's token grid.

Not part of the paper (``fusion.keypoints``, 0 = off). The fusion decoder's max-pooled vector hardly
carries *where* in the image something is: attention averages the tokens' position codes away
(``experiments/block_probe.py`` measures this). The readout gives the action head image coordinates
directly. Per camera, a linear map scores every grid cell for K keypoints; a softmax over the cells
(with a learnt temperature) turns each score map into a distribution, and its expected cell centre is
the keypoint, ``(x, y)`` in ``[-1, 1]`` (x: image column, left to right; y: image row, top to bottom).
With a FiLM-conditioned vision encoder the score maps, too, depend on the instruction, so a keypoint
can follow the object the instruction names.
"""

from __future__ import annotations

import math

import torch
from torch import nn


def grid_side(n_tokens: int, camera: str) -> int:
    """Side of the square token grid holding ``n_tokens`` cells; refuses a count that is not a square."""
    side = math.isqrt(n_tokens)
    if side * side != n_tokens:
        raise ValueError(f"camera {camera!r} gives {n_tokens} image tokens, not a square grid: fusion.keypoints "
                         f"needs square images (set vision.image_size or vision.camera_sizes)")
    return side


def cell_centres(side: int, device=None, low: float = -1.0) -> torch.Tensor:
    """Centres of a ``side x side`` grid's cells in row-major order, ``(side*side, 2)`` as (x, y) in
    [low, 1]: [-1, 1] for the keypoints, [0, 1] (``low = 0``) for the grounding readout's normalised positions."""
    c = (torch.arange(side, device=device, dtype=torch.float32) + 0.5) / side * (1.0 - low) + low
    ys, xs = torch.meshgrid(c, c, indexing="ij")
    return torch.stack([xs.reshape(-1), ys.reshape(-1)], dim=1)


class SpatialKeypoints(nn.Module):
    """``tokens {cam: (B, To, N_cam, D_vis)}`` (row-major square grids) -> ``(B, To, n_cam * K * 2)``.

    The output holds, camera by camera, K (x, y) pairs. ``attention(tokens)`` gives the score
    distributions themselves, ``{cam: (B, To, N_cam, K)}`` (each sums to one over the cells)."""

    def __init__(self, vision_dim: int, k: int, cameras: tuple[str, ...]):
        super().__init__()
        if k < 1:
            raise ValueError(f"SpatialKeypoints needs k >= 1, got {k}")
        self.k = k
        self.cameras = tuple(cameras)
        self.scores = nn.ModuleDict({cam: nn.Linear(vision_dim, k) for cam in self.cameras})
        self.log_temperature = nn.Parameter(torch.zeros(len(self.cameras)))

    @property
    def out_dim(self) -> int:
        return len(self.cameras) * self.k * 2

    def attention(self, tokens: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        out = {}
        for i, cam in enumerate(self.cameras):
            t = tokens[cam]
            grid_side(t.shape[2], cam)
            logits = self.scores[cam](t) / self.log_temperature[i].exp()
            out[cam] = logits.float().softmax(dim=2)
        return out

    def forward(self, tokens: dict[str, torch.Tensor]) -> torch.Tensor:
        parts = []
        for cam, weights in self.attention(tokens).items():
            centres = cell_centres(grid_side(weights.shape[2], cam), weights.device)
            points = torch.einsum("btnk,nc->btkc", weights, centres)
            parts.append(points.flatten(2))
        return torch.cat(parts, dim=-1)
