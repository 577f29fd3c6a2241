"""Modality fusion: a transformer decoder without causal mask, language queries over image tokens.

For every observation frame separately, the language queries ``(B, Lq, d)`` self-attend and
cross-attend to the image tokens of all cameras of that frame. The tokens are tagged either with a
learnt camera embedding and a learnt frame embedding (``fusion.position="learnt"``, this project's
variant) or with one fixed 1-D sine-cosine code over their position in the concatenation of all
cameras' tokens (``"sinusoidal"``, the authors'). The layers are pre-norm GELU with a final LayerNorm
or, as the authors', post-norm ReLU without one (``norm_first``, ``activation``, ``final_norm``); a
linear map brings the tokens to ``d`` unless ``project_memory=False``. The decoded queries are
max-pooled over the valid language positions into one vector per frame, and the To frame vectors are
concatenated: ``(B, To * d)``, the condition of the action head. With ``fusion.keypoints`` K > 0 (not in
the paper) each frame's vector is followed by K soft-argmax image coordinates per camera
(:mod:`robobert.policy.keypoints`): ``(B, To * (d + n_cam * 2K))``.
"""

from __future__ import annotations

import math

import torch
from einops import rearrange, repeat
from torch import nn

from robobert.policy.configuration import FusionConfig
from robobert.policy.keypoints import SpatialKeypoints


def sincos_1d(n: int, dim: int) -> torch.Tensor:
    """The transformer's fixed sine-cosine position code, ``(n, dim)``: even channels
    ``sin(pos * w_i)``, odd channels ``cos(pos * w_i)``, ``w_i = 10000^(-2i/dim)``."""
    pos = torch.arange(n, dtype=torch.float32)[:, None]
    freqs = torch.exp(torch.arange(0, dim, 2, dtype=torch.float32) * (-math.log(10000.0) / dim))
    pe = torch.zeros(n, dim)
    pe[:, 0::2] = torch.sin(pos * freqs)
    pe[:, 1::2] = torch.cos(pos * freqs[: dim // 2])
    return pe


class FusionDecoder(nn.Module):
    """``queries (B, Lq, d), query_mask (B, Lq) bool, tokens {cam: (B, To, N_cam, D_vis)} -> (B, To, out_dim)``,
    ``out_dim = d`` (``+ n_cam * 2K`` keypoint coordinates with ``fusion.keypoints`` K).

    ``query_mask`` False marks padding: padded queries are excluded from the self-attention keys
    and from the max-pool, so adding padding leaves the output unchanged.
    """

    def __init__(self, cfg: FusionConfig, vision_dim: int, cameras: tuple[str, ...], n_obs_steps: int):
        super().__init__()
        d = cfg.d_model
        self.cameras = tuple(cameras)
        self.position = cfg.position
        if cfg.project_memory:
            self.memory_proj = nn.Linear(vision_dim, d)
        elif vision_dim != d:
            raise ValueError(f"fusion.project_memory=False needs image tokens of width d_model={d}, but the vision "
                             f"encoder gives {vision_dim}: set fusion.project_memory=True or match the widths")
        else:
            self.memory_proj = nn.Identity()
        if cfg.position == "learnt":
            self.camera_embed = nn.Parameter(torch.randn(len(cameras), d) * 0.02)
            self.frame_embed = nn.Parameter(torch.randn(n_obs_steps, d) * 0.02)
        self._sincos = torch.zeros(0, d)  # grown on demand to the number of concatenated tokens
        layer = nn.TransformerDecoderLayer(d, cfg.heads, cfg.ff_dim, cfg.dropout, activation=cfg.activation,
                                           batch_first=True, norm_first=cfg.norm_first)
        self.decoder = nn.TransformerDecoder(layer, cfg.layers, norm=nn.LayerNorm(d) if cfg.final_norm else None)
        self.keypoints = SpatialKeypoints(vision_dim, cfg.keypoints, self.cameras) if cfg.keypoints else None
        self.out_dim = d + (self.keypoints.out_dim if self.keypoints is not None else 0)

    def memory(self, tokens: dict[str, torch.Tensor]) -> torch.Tensor:
        """Image tokens of all cameras -> ``(B, To, sum_cam N_cam, d)``, tagged with camera and frame
        embeddings (``learnt``) or the sine-cosine code of each token's place in the concatenation."""
        if self.position == "sinusoidal":
            mem = self.memory_proj(torch.cat([tokens[cam] for cam in self.cameras], dim=2))
            return mem + self.position_code(mem.shape[2]).to(device=mem.device, dtype=mem.dtype)
        parts = []
        for i, cam in enumerate(self.cameras):
            parts.append(self.memory_proj(tokens[cam]) + self.camera_embed[i])
        mem = torch.cat(parts, dim=2)
        return mem + self.frame_embed[: mem.shape[1], None, :]

    def position_code(self, n: int) -> torch.Tensor:
        """The fixed code of ``n`` concatenated tokens, ``(n, d)`` (computed once per length)."""
        if self._sincos.shape[0] < n:
            self._sincos = sincos_1d(n, self.decoder.layers[0].linear1.in_features)
        return self._sincos[:n]

    def forward(self, queries: torch.Tensor, query_mask: torch.Tensor,
                tokens: dict[str, torch.Tensor]) -> torch.Tensor:
        mem = self.memory(tokens)
        b, to = mem.shape[:2]
        mem = rearrange(mem, "b t m d -> (b t) m d")
        q = repeat(queries, "b l d -> (b t) l d", t=to)
        valid = repeat(query_mask, "b l -> (b t) l", t=to)
        out = self.decoder(q, mem, tgt_key_padding_mask=~valid)
        out = out.masked_fill(~valid[..., None], float("-inf")).amax(dim=1)
        out = rearrange(out, "(b t) d -> b t d", b=b, t=to)
        if self.keypoints is not None:
            out = torch.cat([out, self.keypoints(tokens).to(out.dtype)], dim=-1)
        return out
