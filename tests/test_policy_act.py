"""Receding-horizon control with act(): history, queue, re-planning, caching of encoded frames."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from robobert.policy import RoboBERTPolicy
from robobert.policy.testing import make_tiny_bert, micro_config

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def policy(bert):
    p = RoboBERTPolicy(micro_config(text_encoder_path=bert, gripper_index=None, proprio_dim=2))
    a = p.config.action_dim
    p.set_action_stats({"min": -2 * np.ones(a), "max": 2 * np.ones(a)})
    return p


def _frames(n, seed=0):
    rng = np.random.default_rng(seed)
    return [{"images": {"rgb_static": rng.integers(0, 256, (40, 40, 3), dtype=np.uint8),
                        "rgb_gripper": rng.integers(0, 256, (24, 24, 3), dtype=np.uint8)},
             "proprio": rng.standard_normal(2).astype(np.float32)} for _ in range(n)]


def _window(frames):
    """Stack frames (oldest first) into predict_chunk's batched inputs (B=1)."""
    images = {c: np.stack([f["images"][c] for f in frames])[None] for c in frames[0]["images"]}
    return images, np.stack([f["proprio"] for f in frames])[None]


def test_act_executes_chunk_indices_and_replans_on_the_right_window(policy):
    cfg = policy.config
    to, ta = cfg.n_obs_steps, cfg.n_action_steps
    frames = _frames(2 * ta)
    session = policy.new_session(seed=7)
    executed = [policy.act(f, "open the drawer", session) for f in frames[: ta + 1]]
    assert session.plans == 2
    gen = torch.Generator().manual_seed(7)
    first = policy.predict_chunk(*_window([frames[0]] * to)[:1], "open the drawer",
                                 proprio=_window([frames[0]] * to)[1], generator=gen)
    images, prop = _window(frames[ta + 1 - to: ta + 1])
    second = policy.predict_chunk(images, "open the drawer", proprio=prop, generator=gen)
    expected = np.concatenate([first[0, to - 1: to - 1 + ta].numpy(), second[0, to - 1: to].numpy()])
    np.testing.assert_allclose(np.stack(executed), expected, rtol=1e-5, atol=1e-5)


def test_each_frame_is_encoded_at_most_once_and_only_when_needed(policy):
    cfg = policy.config
    session = policy.new_session(seed=0)
    steps = 2 * cfg.n_action_steps + 1  # plans at steps 0, Ta and 2*Ta
    for f in _frames(steps, seed=1):
        policy.act(f, "push the button", session)
    assert session.plans == 3
    # the first plan encodes its single (repeated) frame; each later plan needs To frames of which the
    # older To-1 were encoded during the previous steps, so To frames are encoded per later plan.
    assert session.encoded_frames == 1 + 2 * cfg.n_obs_steps
    assert all(f.tokens is not None for f in session.frames)


def test_new_instruction_replans_and_reset_clears(policy):
    frames = _frames(4, seed=2)
    session = policy.new_session(seed=0)
    policy.act(frames[0], "open the drawer", session)
    queries = session.queries
    policy.act(frames[1], "open the drawer", session)
    assert session.plans == 1 and session.queries is queries
    policy.act(frames[2], "close the drawer", session)
    assert session.plans == 2 and session.instruction == "close the drawer"
    assert session.queries is not queries  # the connector output follows the instruction
    assert len(session.queue) == policy.config.n_action_steps - 1
    policy.reset(session)
    assert not session.queue and not session.frames and session.instruction is None
    policy.act(frames[3], "close the drawer", session)
    assert session.plans == 3
    assert len(set(map(id, session.frames))) == 1  # history padded by repeating the first frame


def test_default_session_and_gripper_binarised(tmp_path):
    bert = make_tiny_bert(tmp_path / "bert")
    p = RoboBERTPolicy(micro_config(text_encoder_path=bert, action_dim=4, gripper_index=-1))
    p.set_action_stats({"min": -np.ones(4), "max": np.ones(4)})
    frames = _frames(6, seed=3)
    actions = np.stack([p.act({"images": f["images"]}, "open the drawer") for f in frames])
    assert set(np.unique(actions[:, -1])) <= {-1.0, 1.0}
    assert not np.isin(actions[:, :-1], [-1.0, 1.0]).all()
    assert p._session.plans == 2
    p.reset()
    assert not p._session.queue and not p._session.frames


def test_executed_slice_and_postprocess_are_the_policy_configs():
    from robobert.policy import make_preset

    cfg = make_preset("paper")  # To 2, T 16, Ta 9: executed from the newest observed frame on
    assert cfg.executed_slice() == slice(1, 10) and cfg.executed_slice(whole_horizon=True) == slice(1, 16)
    raw = np.array([[0.3, -0.2, 0.0, 0.1, 0.0, 0.0, -0.4], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
                    [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 2.5]], dtype=np.float32)
    out = cfg.postprocess_chunk(raw)
    assert out[:, -1].tolist() == [-1.0, 1.0, 1.0]  # by sign; an exact 0 counts as open
    np.testing.assert_array_equal(out[:, :-1], raw[:, :-1]) and raw[0, -1] == np.float32(-0.4)  # a copy
    assert raw[0, -1] == np.float32(-0.4)
    cfg.gripper_index = None
    np.testing.assert_array_equal(cfg.postprocess_chunk(raw), raw)
