"""Modality fusion: a transformer decoder without causal mask, language queries over image tokens.

For every observation frame separately, the language queries ``(B, Lq, d)`` self-attend and
cross-attend to the image tokens of all cameras of that frame (each camera's tokens tagged with a
learned camera embedding, the frame with a learned frame embedding). The decoded queries are
max-pooled over the valid language positions into one vector per frame, and the To frame vectors are
concatenated: ``(B, To * d)``, the condition of the action head. With ``fusion.keypoints`` K > 0 (not in
the paper) each frame's vector is followed by K soft-argmax image coordinates per camera
(:mod:`robobert.policy.keypoints`): ``(B, To * (d + n_cam * 2K))``.
"""

from __future__ import annotations

import torch
from einops import rearrange, repeat
from torch import nn

from robobert.policy.configuration import FusionConfig
from robobert.policy.keypoints import SpatialKeypoints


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
        self.memory_proj = nn.Linear(vision_dim, d)
        self.camera_embed = nn.Parameter(torch.randn(len(cameras), d) * 0.02)
        self.frame_embed = nn.Parameter(torch.randn(n_obs_steps, d) * 0.02)
        layer = nn.TransformerDecoderLayer(d, cfg.heads, cfg.ff_dim, cfg.dropout, activation="gelu",
                                           batch_first=True, norm_first=True)
        self.decoder = nn.TransformerDecoder(layer, cfg.layers, norm=nn.LayerNorm(d))
        self.keypoints = SpatialKeypoints(vision_dim, cfg.keypoints, self.cameras) if cfg.keypoints else None
        self.out_dim = d + (self.keypoints.out_dim if self.keypoints is not None else 0)

    def memory(self, tokens: dict[str, torch.Tensor]) -> torch.Tensor:
        """Image tokens of all cameras -> ``(B, To, sum_cam N_cam, d)`` with camera and frame embeddings."""
        parts = []
        for i, cam in enumerate(self.cameras):
            parts.append(self.memory_proj(tokens[cam]) + self.camera_embed[i])
        mem = torch.cat(parts, dim=2)
        return mem + self.frame_embed[: mem.shape[1], None, :]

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
