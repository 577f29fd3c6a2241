"""Frames shrunk to the policy's input size where the samples are made (``DataConfig.image_sizes``)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from robobert.data import DataConfig, WindowShape, build_datasets

WINDOWS = WindowShape(cameras=("rgb_static", "rgb_gripper"), n_obs_steps=2, horizon=16)
from robobert.data.resize import resize_frames
from robobert.policy.vision import ImagePreprocessor


def test_shrink_matches_the_policy_float_resize_within_one_grey_level():
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (2, 200, 200, 3), dtype=np.uint8)
    small = resize_frames(frames, 96)
    assert small.shape == (2, 96, 96, 3) and small.dtype == np.uint8
    pre = ImagePreprocessor((0.0, 0.0, 0.0), (1.0, 1.0, 1.0))  # identity normalisation: pixels in [0, 1]
    ref = pre(torch.from_numpy(frames), 96)
    got = pre(torch.from_numpy(small), 96)  # already 96: the policy does not resize again
    assert (got - ref).abs().max() <= 1.0 / 255 + 1e-6


def test_frames_at_the_size_pass_through_smaller_ones_are_enlarged_and_bad_shapes_are_named():
    frames = np.random.default_rng(1).integers(0, 256, (2, 84, 84, 3), dtype=np.uint8)
    assert resize_frames(frames, 84) is frames and resize_frames(frames, None) is frames
    big = resize_frames(frames, 224)
    assert big.shape == (2, 224, 224, 3) and big.dtype == np.uint8
    pre = ImagePreprocessor((0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    assert (pre(torch.from_numpy(big), 224) - pre(torch.from_numpy(frames), 224)).abs().max() <= 1.0 / 255 + 1e-6
    with pytest.raises(ValueError, match=r"\(To, H, W, 3\)"):
        resize_frames(np.zeros((2, 100, 100, 4), np.uint8), 50)


def test_datasets_deliver_images_at_the_configured_size(tmp_path):
    from robobert.data import SyntheticSpec, convert, make_calvin_dataset

    src = make_calvin_dataset(tmp_path / "calvin", SyntheticSpec(n_episodes=2, frames_per_episode=24, window=12,
                                                                 stride=12, static_size=64, gripper_size=24,
                                                                 full_keys=False))
    store = convert(src, tmp_path / "store", progress=False).path
    plain, _ = build_datasets(DataConfig(path=str(store), val_fraction=0.0), WINDOWS)
    small, _ = build_datasets(DataConfig(path=str(store), val_fraction=0.0,
                                         image_sizes={"rgb_static": 32, "rgb_gripper": 32}), WINDOWS)
    torch.manual_seed(0)
    a = plain[3]
    torch.manual_seed(0)
    b = small[3]
    assert tuple(b["images"]["rgb_static"].shape) == (2, 32, 32, 3)
    assert tuple(b["images"]["rgb_gripper"].shape) == (2, 32, 32, 3)
    expected = resize_frames(a["images"]["rgb_static"].numpy(), 32)
    assert np.array_equal(b["images"]["rgb_static"].numpy(), expected)
    assert torch.equal(a["actions"], b["actions"]) and a["instruction"] == b["instruction"]


def test_align_data_with_policy_asks_for_the_policy_input_sizes():
    from robobert.policy import make_preset
    from robobert.train import RunConfig, align_data_with_policy

    cfg = align_data_with_policy(RunConfig(policy=make_preset("tiny")))
    assert cfg.data.image_sizes == {"rgb_static": 96}
    paper = align_data_with_policy(RunConfig(policy=make_preset("paper")))
    assert paper.data.image_sizes == {"rgb_static": 224, "rgb_gripper": 224}


def test_loss_on_images_resized_in_the_dataset_matches_the_policy_resizing_them(tmp_path):
    """The fast path (resize where samples are made) against the plain one (the policy resizes) on one batch."""
    from torch.utils.data import default_collate

    from robobert.data import SyntheticSpec, convert, make_calvin_dataset
    from robobert.policy import RoboBERTPolicy
    from robobert.policy.testing import make_tiny_bert, micro_config

    src = make_calvin_dataset(tmp_path / "calvin", SyntheticSpec(n_episodes=2, frames_per_episode=24, window=12,
                                                                 stride=12, static_size=64, gripper_size=24,
                                                                 full_keys=False))
    store = convert(src, tmp_path / "store", progress=False).path
    torch.manual_seed(0)
    policy = RoboBERTPolicy(micro_config(text_encoder_path=make_tiny_bert(tmp_path / "bert")))
    sizes = {c: policy.config.vision.size_for(c) for c in policy.config.cameras}
    common = dict(path=str(store), val_fraction=0.0, use_proprio=False)
    plain, _ = build_datasets(DataConfig(**common), policy.config)
    fast, _ = build_datasets(DataConfig(**common, image_sizes=sizes), policy.config)
    policy.set_action_stats(plain.action_stats)
    losses = []
    for ds in (plain, fast):
        torch.manual_seed(1)
        batch = default_collate([ds[i] for i in range(4)])
        torch.manual_seed(2)
        losses.append(float(policy.loss(batch)[0].detach()))
    assert losses[0] == pytest.approx(losses[1], rel=2e-3, abs=1e-4), losses


def test_loss_does_not_depend_on_the_thread_count():
    from robobert.policy import RoboBERTPolicy, make_preset

    torch.manual_seed(0)
    policy = RoboBERTPolicy(make_preset("tiny"))
    policy.set_action_stats({"min": -np.ones(7, np.float32), "max": np.ones(7, np.float32)})
    g = torch.Generator().manual_seed(0)
    batch = {"images": {"rgb_static": torch.randint(0, 256, (4, 2, 96, 96, 3), dtype=torch.uint8, generator=g),
                        "rgb_gripper": torch.randint(0, 256, (4, 2, 84, 84, 3), dtype=torch.uint8, generator=g)},
             "actions": torch.rand(4, 16, 7, generator=g) * 2 - 1, "instruction": ["open the drawer"] * 4}
    before = torch.get_num_threads()
    losses = []
    try:
        for n in (1, 2):
            torch.set_num_threads(n)
            torch.manual_seed(3)
            losses.append(float(policy.loss(batch)[0].detach()))
    finally:
        torch.set_num_threads(before)
    assert losses[0] == pytest.approx(losses[1], rel=1e-5), losses


def test_object_labels_are_scaled_with_their_images():
    from robobert.data.resize import resize_labels

    labels = np.array([[[100.0, 50.0, 1.0], [0.0, 0.0, -1.0]]], np.float32)  # (To=1, K=2, 3), 200x200 images
    out = resize_labels(labels, (200, 200), 96)
    np.testing.assert_allclose(out[0, 0], [48.0, 24.0, 1.0])
    np.testing.assert_allclose(out[0, 1], [0.0, 0.0, -1.0])
    assert resize_labels(labels, (96, 96), 96) is labels and labels[0, 0, 0] == 100.0
