"""Freezing rules of the two training stages (the policy's Freezing, the recipe's map onto it) and the
optimizer parameter groups."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from robobert.config import STAGES
from robobert.policy import Freezing, RoboBERTPolicy
from robobert.policy.configuration import VisionConfig
from robobert.policy.testing import make_tiny_clip, micro_config
from robobert.train.config import STAGE_FREEZING, RunConfig, stage_freezing

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def folders(bert, tmp_path_factory):
    return bert, make_tiny_clip(tmp_path_factory.mktemp("clip3"), layers=3)


def _batch(cfg, b=4):
    g = torch.Generator().manual_seed(0)
    return {"images": {c: torch.randint(0, 256, (b, cfg.n_obs_steps, 32, 32, 3), dtype=torch.uint8, generator=g)
                       for c in cfg.cameras},
            "actions": torch.rand(b, cfg.horizon, cfg.action_dim, generator=g) * 2 - 1,
            "instruction": ["open the drawer", "push the button"] * (b // 2)}


def _policy(folders, **kw):
    bert, clip = folders
    kw.setdefault("vision", "clip")
    policy = RoboBERTPolicy(micro_config(text_encoder_path=bert, vision_path=clip, **kw))
    a = policy.config.action_dim
    policy.set_action_stats({"min": -np.ones(a), "max": np.ones(a)})
    return policy


def test_stage1_step_changes_only_the_last_vit_block(folders):
    policy = _policy(folders)
    policy.freeze(STAGE_FREEZING["stage1"])
    before = {n: p.detach().clone() for n, p in policy.named_parameters()}
    opt = torch.optim.AdamW(policy.parameter_groups(1e-2, weight_decay=0.1))
    policy.train()
    loss, _ = policy.loss(_batch(policy.config))
    loss.backward()
    opt.step()
    after = dict(policy.named_parameters())
    layers = "vision.model.vision_model.encoder.layers." if hasattr(policy.vision.model, "vision_model") \
        else "vision.model.encoder.layers."
    last = f"{layers}{policy.vision.num_blocks - 1}."
    frozen_changed, trained_unchanged = [], []
    for name, p0 in before.items():
        changed = not torch.equal(p0, after[name].detach())
        should_train = (name.startswith(last) or name.split(".")[0] in ("connector", "fusion", "head")) \
            and "post_layernorm" not in name
        if should_train and not changed and after[name].grad is not None:
            trained_unchanged.append(name)
        if not should_train and changed:
            frozen_changed.append(name)
        if not should_train:
            assert not after[name].requires_grad, name
    assert not frozen_changed, f"frozen parameters changed: {frozen_changed[:5]}"
    assert not trained_unchanged, f"trainable parameters did not move: {trained_unchanged[:5]}"
    assert any(n.startswith(last) and not torch.equal(before[n], after[n].detach()) for n in before)
    assert any(n.startswith("text_encoder.") for n in before)  # BERT present, and (above) untouched


def test_stage2_trains_the_whole_vit_but_not_the_frozen_bert(folders):
    policy = _policy(folders)
    policy.freeze(STAGE_FREEZING["stage2"])
    counts = policy.parameter_counts()
    assert counts["text_encoder"]["trainable"] == 0
    post = sum(p.numel() for p in policy.vision.core.post_layernorm.parameters())  # acts on CLS only: unused
    assert counts["vision"]["trainable"] == counts["vision"]["total"] - post
    policy.freeze(STAGE_FREEZING["stage1"])
    assert policy.parameter_counts()["vision"]["trainable"] < counts["vision"]["trainable"]


def test_freeze_blocks_config_and_unknown_stage(folders):
    policy = _policy(folders, vision=VisionConfig(backbone="clip", model=str(folders[1]), freeze_blocks=1,
                                                  image_size=32))
    policy.freeze(STAGE_FREEZING["stage1"])
    blocks = policy.vision.core.encoder.layers
    assert [any(p.requires_grad for p in b.parameters()) for b in blocks] == [False, True, True]
    with pytest.raises(ValueError, match="unknown training stage"):
        stage_freezing("stage3")
    with pytest.raises(TypeError, match="Freezing"):  # the policy takes what is frozen, not a stage's name
        policy.freeze("stage1")
    with pytest.raises(ValueError, match="Freezing.vision"):
        Freezing(vision="most")


def test_the_recipe_maps_each_stage_onto_a_freezing():
    """The paper: stage 1 freezes the vision encoder's leading blocks, stage 2 and direct nothing."""
    assert set(STAGE_FREEZING) == set(STAGES)
    assert STAGE_FREEZING["stage1"] == Freezing(vision="leading")
    assert STAGE_FREEZING["stage2"] == STAGE_FREEZING["direct"] == Freezing()
    assert RunConfig().stage1.freezing == Freezing(vision="leading") and RunConfig().stage2.freezing == Freezing()


def test_frozen_modules_stay_in_eval_mode(folders):
    policy = _policy(folders)
    policy.freeze(STAGE_FREEZING["stage1"])
    policy.train()
    assert not policy.text_encoder.training and not policy.text_encoder.model.training
    blocks = policy.vision.core.encoder.layers
    assert not blocks[0].training and blocks[-1].training
    assert policy.fusion.training and policy.head.training
    policy.freeze(STAGE_FREEZING["stage2"])
    assert blocks[0].training and not policy.text_encoder.training


def test_parameter_groups(folders):
    policy = _policy(folders)
    policy.freeze(STAGE_FREEZING["stage2"])
    groups = policy.parameter_groups(1e-4, encoder_lr=1e-5, weight_decay=0.05)
    by_name = {g["name"]: g for g in groups}
    assert set(by_name) == {"encoder_decay", "encoder_no_decay", "policy_decay", "policy_no_decay"}
    assert by_name["encoder_decay"]["lr"] == 1e-5 and by_name["policy_decay"]["lr"] == 1e-4
    assert by_name["policy_no_decay"]["weight_decay"] == 0.0 and by_name["policy_decay"]["weight_decay"] == 0.05
    ids = [id(p) for g in groups for p in g["params"]]
    assert len(ids) == len(set(ids)) == len(policy.trainable_parameters())
    names = {id(p): n for n, p in policy.named_parameters()}
    for p in by_name["policy_decay"]["params"] + by_name["encoder_decay"]["params"]:
        assert p.ndim >= 2 and "norm" not in names[id(p)] and "embed" not in names[id(p)]
    assert any("latents" in names[id(p)] for p in by_name["policy_no_decay"]["params"])

    class Cfg:
        lr, encoder_lr, weight_decay = 3e-4, None, 0.0

    assert {g["lr"] for g in policy.parameter_groups(Cfg())} == {3e-4}


def test_scratch_cnn_trains_in_stage1(folders):
    """The from-scratch CNN has nothing pretrained to protect: stage 1 trains it unless freeze_blocks says so."""
    policy = RoboBERTPolicy(micro_config(text_encoder_path=folders[0], vision="conv"))
    policy.freeze(STAGE_FREEZING["stage1"])
    counts = policy.parameter_counts()["vision"]
    assert counts["trainable"] == counts["total"] > 0
    cfg = micro_config(text_encoder_path=folders[0],
                       vision=VisionConfig(backbone="conv", conv_channels=(8, 16), conv_dim=16, freeze_blocks=1))
    policy = RoboBERTPolicy(cfg)
    policy.freeze(STAGE_FREEZING["stage1"])
    assert not any(p.requires_grad for p in policy.vision.blocks[0].parameters())
    assert all(p.requires_grad for p in policy.vision.blocks[1].parameters())
