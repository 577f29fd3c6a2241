"""Bad input gets a clear error naming the problem."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from robobert.config import ConfigError
from robobert.policy import PolicyConfig, RoboBERTPolicy, make_preset
from robobert.policy.testing import make_tiny_bert, micro_config

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def policy(bert):
    p = RoboBERTPolicy(micro_config(text_encoder_path=bert, proprio_dim=3))
    p.set_action_stats({"min": -np.ones(7), "max": np.ones(7)})
    return p


def _batch(b=2, to=2, t=8):
    return {"images": {"rgb_static": torch.zeros(b, to, 32, 32, 3, dtype=torch.uint8),
                       "rgb_gripper": torch.zeros(b, to, 24, 24, 3, dtype=torch.uint8)},
            "proprio": torch.zeros(b, to, 3), "actions": torch.zeros(b, t, 7), "instruction": ["open the drawer"] * b}


def _obs():
    return {"images": {"rgb_static": np.zeros((32, 32, 3), np.uint8), "rgb_gripper": np.zeros((24, 24, 3), np.uint8)},
            "proprio": np.zeros(3, np.float32)}


def test_missing_camera(policy):
    batch = _batch()
    del batch["images"]["rgb_gripper"]
    with pytest.raises(KeyError, match="missing camera.*rgb_gripper"):
        policy.loss(batch)
    obs = _obs()
    del obs["images"]["rgb_static"]
    with pytest.raises(KeyError, match="missing camera.*rgb_static"):
        policy.act(obs, "open the drawer", policy.new_session())


def test_wrong_image_shapes(policy):
    batch = _batch()
    batch["images"]["rgb_static"] = torch.zeros(2, 2, 3, 32, 32, dtype=torch.uint8)
    with pytest.raises(ValueError, match="channel-last"):
        policy.loss(batch)
    batch = _batch()
    batch["images"]["rgb_static"] = torch.zeros(2, 2, 32, 32, 4, dtype=torch.uint8)
    with pytest.raises(ValueError, match="3 RGB channels"):
        policy.loss(batch)
    with pytest.raises(ValueError, match="n_obs_steps=2"):
        policy.loss(_batch(to=3))
    obs = _obs()
    obs["images"]["rgb_static"] = np.zeros((1, 32, 32, 3), np.uint8)
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        policy.act(obs, "open the drawer", policy.new_session())
    batch = _batch()
    batch["images"]["rgb_static"] = torch.zeros(2, 2, 32, 32, 3) + 255.0
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        policy.loss(batch)
    with pytest.raises(ValueError, match="actions must have shape"):
        policy.loss(_batch(t=5))


def test_nan_inputs(policy):
    batch = _batch()
    batch["images"]["rgb_static"] = torch.full((2, 2, 32, 32, 3), float("nan"))
    with pytest.raises(ValueError, match=r"images\['rgb_static'\] contains NaN"):
        policy.loss(batch)
    batch = _batch()
    batch["proprio"][0, 1, 2] = float("nan")
    with pytest.raises(ValueError, match="proprio contains NaN"):
        policy.loss(batch)
    batch = _batch()
    batch["actions"][1, 3, 0] = float("inf")
    with pytest.raises(ValueError, match="actions contains NaN"):
        policy.loss(batch)
    obs = _obs()
    obs["proprio"][0] = np.nan
    with pytest.raises(ValueError, match="proprio contains NaN"):
        policy.act(obs, "open the drawer", policy.new_session())


def test_missing_proprio_and_instruction(policy):
    obs = _obs()
    del obs["proprio"]
    with pytest.raises(ValueError, match="proprio_dim=3"):
        policy.act(obs, "open the drawer", policy.new_session())
    batch = _batch()
    del batch["instruction"]
    with pytest.raises(ValueError, match="instruction"):
        policy.loss(batch)
    with pytest.raises(ValueError, match="instruction"):
        policy.act(_obs(), "", policy.new_session())


def test_unknown_preset_and_bad_configs():
    with pytest.raises(ConfigError, match="unknown policy preset 'huge'.*paper.*tiny"):
        make_preset("huge")
    with pytest.raises(ConfigError, match="unknown PolicyConfig field"):
        make_preset("tiny", action_dims=4)
    with pytest.raises(ConfigError, match="horizon"):
        PolicyConfig(n_obs_steps=2, n_action_steps=16, horizon=16)
    with pytest.raises(ConfigError, match="gripper_index"):
        PolicyConfig(action_dim=4, gripper_index=4)
    with pytest.raises(ConfigError, match="not one of"):
        PolicyConfig.from_dict({"normalization": "gaussian"})
    assert make_preset("tiny", cameras=("front",), action_dim=4).vision.camera_sizes == {}


def test_stats_errors(policy):
    with pytest.raises(ValueError, match=r"shape \(7,\)"):
        policy.set_action_stats({"min": np.zeros(3), "max": np.ones(3)})
    with pytest.raises(ValueError, match="lack"):
        policy.set_action_stats({"mean": np.zeros(7)})


def test_missing_stats_is_reported(tmp_path):
    bert = make_tiny_bert(tmp_path / "bert")
    p = RoboBERTPolicy(micro_config(text_encoder_path=bert, proprio_dim=3))
    with pytest.raises(RuntimeError, match="set_action_stats"):
        p.loss(_batch())


@pytest.mark.parametrize("name", ["paper", "tiny"])
def test_presets_round_trip_through_json(name, tmp_path):
    cfg = make_preset(name)
    cfg.save(tmp_path / "config.json")
    assert PolicyConfig.load(tmp_path / "config.json") == cfg
    assert cfg.name == name


def test_lang_emb_errors(policy):
    batch = _batch()
    batch["lang_emb"], batch["lang_mask"] = policy.encode_instructions(batch["instruction"])
    bad = dict(batch, lang_mask=torch.zeros_like(batch["lang_mask"]))
    with pytest.raises(ValueError, match="without any valid token"):
        policy.loss(bad)
    bad = dict(batch, lang_emb=batch["lang_emb"][..., :5])
    with pytest.raises(ValueError, match="lang_emb must have shape"):
        policy.loss(bad)
    nan = batch["lang_emb"].clone()
    nan[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="lang_emb contains NaN"):
        policy.loss(dict(batch, lang_emb=nan))
