"""Spatial keypoints (``fusion.keypoints``): soft-argmax image coordinates beside the fused vector.
Not in the paper; an option of the CPU presets, tested like the rest of the policy."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from robobert.config import ConfigError
from robobert.policy import RoboBERTPolicy
from robobert.policy.configuration import FusionConfig, VisionConfig
from robobert.policy.keypoints import SpatialKeypoints, cell_centres
from robobert.policy.testing import micro_config

torch.set_num_threads(1)


def _policy(bert, k: int, film: bool = False, seed: int = 0, image_size: int | None = 32) -> RoboBERTPolicy:
    torch.manual_seed(seed)
    vision = VisionConfig(backbone="conv", pretrained=False, image_size=image_size, conv_channels=(8, 16),
                          conv_dim=16, language_film=film)
    cfg = micro_config(text_encoder_path=bert, vision=vision, gripper_index=None,
                       fusion=FusionConfig(d_model=32, layers=1, heads=2, ff_dim=64, dropout=0.0, keypoints=k))
    p = RoboBERTPolicy(cfg)
    p.set_action_stats({"min": -np.ones(7), "max": np.ones(7)})
    return p


def _window(seed=0, static=(40, 40), gripper=(24, 24)):
    rng = np.random.default_rng(seed)
    return {"rgb_static": rng.integers(0, 256, (1, 2, *static, 3), dtype=np.uint8),
            "rgb_gripper": rng.integers(0, 256, (1, 2, *gripper, 3), dtype=np.uint8)}


def test_a_bright_cell_is_found_where_it_is():
    side, dim = 6, 4
    kp = SpatialKeypoints(dim, 1, ("cam",))
    with torch.no_grad():
        kp.scores["cam"].weight.zero_()
        kp.scores["cam"].bias.zero_()
        kp.scores["cam"].weight[0, 2] = 50.0  # keypoint 0 looks at feature 2
    for row, col in ((0, 0), (1, 4), (5, 2)):
        tokens = torch.zeros(1, 1, side * side, dim)
        tokens[0, 0, row * side + col, 2] = 1.0
        x, y = kp({"cam": tokens})[0, 0].tolist()
        assert x == pytest.approx((col + 0.5) / side * 2 - 1, abs=1e-4)  # x follows the column
        assert y == pytest.approx((row + 0.5) / side * 2 - 1, abs=1e-4)  # y follows the row
    weights = kp.attention({"cam": tokens})["cam"]
    torch.testing.assert_close(weights.sum(dim=2), torch.ones(1, 1, 1))


def test_uniform_scores_give_the_image_centre():
    kp = SpatialKeypoints(8, 3, ("a", "b"))
    with torch.no_grad():
        for lin in kp.scores.values():
            lin.weight.zero_()
            lin.bias.zero_()
    out = kp({"a": torch.randn(2, 1, 16, 8), "b": torch.randn(2, 1, 9, 8)})
    assert out.shape == (2, 1, 2 * 3 * 2) and kp.out_dim == 12
    torch.testing.assert_close(out, torch.zeros_like(out), atol=1e-6, rtol=0)
    assert cell_centres(3).tolist()[0] == pytest.approx([-2 / 3, -2 / 3])


def test_a_grid_that_is_not_square_is_refused():
    kp = SpatialKeypoints(8, 2, ("cam",))
    with pytest.raises(ValueError, match="not a square grid"):
        kp({"cam": torch.randn(1, 1, 12, 8)})


def test_condition_width_and_training(bert):
    policy = _policy(bert, k=3)
    cfg = policy.config
    assert cfg.cond_dim == cfg.n_obs_steps * (32 + 2 * 3 * 2)
    assert policy.fusion.out_dim == 32 + 12
    batch = {"images": {c: torch.as_tensor(v) for c, v in _window().items()},
             "actions": torch.rand(1, cfg.horizon, 7) * 2 - 1, "instruction": ["lift the red block"]}
    loss, _ = policy.loss(batch)
    loss.backward()
    grads = [p.grad for p in policy.fusion.keypoints.parameters()]
    assert all(g is not None and torch.isfinite(g).all() and g.abs().sum() > 0 for g in grads)


def test_keypoints_move_with_the_image(bert):
    """The coordinates are read from the image: a shifted image gives other keypoints."""
    policy = _policy(bert, k=4)
    images = {c: torch.as_tensor(v) for c, v in _window(seed=1).items()}
    shifted = {c: torch.roll(v, shifts=6, dims=3) for c, v in images.items()}
    with torch.no_grad():
        a = policy.fusion.keypoints(policy.encode_images(images))
        b = policy.fusion.keypoints(policy.encode_images(shifted))
    assert a.shape == (1, 2, 2 * 4 * 2)
    assert not torch.allclose(a, b, atol=1e-3)


def test_act_matches_predict_chunk_with_keypoints_and_film(bert):
    policy = _policy(bert, k=2, film=True)
    with torch.no_grad():
        for lin in policy.vision.film:
            lin.weight.normal_(0.0, 0.5)
    window = _window(seed=2)
    first = {c: v[:, :1].repeat(2, axis=1) for c, v in window.items()}  # the first plan repeats frame 0
    chunk = policy.predict_chunk(first, "open the drawer", generator=torch.Generator().manual_seed(0))
    session = policy.new_session(seed=0)
    actions = [policy.act({"images": {c: v[0, t] for c, v in window.items()}}, "open the drawer", session)
               for t in range(2)]
    np.testing.assert_allclose(np.stack(actions), chunk[0, 1:3].numpy(), atol=1e-5)


def test_non_square_images_are_refused_with_keypoints(bert):
    policy = _policy(bert, k=2, image_size=None)
    with pytest.raises(ValueError, match="square images"):
        policy.predict_chunk(_window(static=(40, 48)), "open the drawer")
    _policy(bert, k=0, image_size=None).predict_chunk(_window(static=(40, 48)), "open the drawer")


def test_checkpoint_round_trip(bert, tmp_path):
    policy = _policy(bert, k=2)
    with torch.no_grad():
        policy.fusion.keypoints.log_temperature.fill_(-0.7)
    policy.save_pretrained(tmp_path / "ckpt")
    loaded = RoboBERTPolicy.from_pretrained(tmp_path / "ckpt")
    assert loaded.config.fusion.keypoints == 2
    window = _window(seed=3)
    a = policy.predict_chunk(window, "open the drawer", generator=torch.Generator().manual_seed(0))
    b = loaded.predict_chunk(window, "open the drawer", generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(a, b)


def test_negative_keypoints_rejected():
    with pytest.raises(ConfigError, match="keypoints"):
        FusionConfig(keypoints=-1)
