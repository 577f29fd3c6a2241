"""A tiny policy overfits a fixed batch, and its sampled chunks then reproduce the demonstrations."""

from __future__ import annotations

import numpy as np
import torch

from robobert.policy import RoboBERTPolicy
from robobert.policy.configuration import UnetConfig
from robobert.policy.testing import make_tiny_bert, micro_config


def test_tiny_policy_overfits_a_fixed_batch(tmp_path):
    torch.set_num_threads(1)
    torch.manual_seed(0)
    a = 3
    cfg = micro_config(text_encoder_path=make_tiny_bert(tmp_path / "bert"), action_dim=a, cameras=("rgb_static",),
                       image_size=None, gripper_index=None,
                       unet=UnetConfig(down_dims=(32, 64), kernel_size=3, n_groups=8, step_embed_dim=32))
    policy = RoboBERTPolicy(cfg)
    policy.set_action_stats({"min": -np.ones(a), "max": np.ones(a)})
    b, repeats = 4, 8
    g = torch.Generator().manual_seed(0)
    t = torch.linspace(0, 1, cfg.horizon)
    actions = torch.stack([torch.stack([0.8 * torch.sin(3 * t + i + j) for j in range(a)], -1) for i in range(b)])
    images = torch.randint(0, 256, (b, 2, 32, 32, 3), dtype=torch.uint8, generator=g)
    sentences = ["open the drawer", "push the button", "close the drawer", "lift the red block"]
    batch = {"images": {"rgb_static": images.repeat(repeats, 1, 1, 1, 1)}, "actions": actions.repeat(repeats, 1, 1),
             "instruction": sentences * repeats}

    def mean_loss():
        torch.manual_seed(123)
        with torch.no_grad():
            return float(np.mean([policy.loss(batch)[0].item() for _ in range(4)]))

    def chunk_error():
        chunk = policy.predict_chunk({"rgb_static": images}, sentences, generator=torch.Generator().manual_seed(0))
        return (chunk - actions).abs().mean().item()

    start, start_err = mean_loss(), chunk_error()
    opt = torch.optim.AdamW(policy.parameter_groups(2e-3))
    policy.train()
    for _ in range(200):
        loss, _ = policy.loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    end = mean_loss()
    assert end < start / 10, (start, end)
    end_err = chunk_error()  # denoising sampled chunks from noise now lands near the demonstrations
    assert end_err < 0.5 * start_err, (start_err, end_err)
