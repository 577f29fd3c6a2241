"""Frames shrunk to the policy's input size where the samples are made (``DataConfig.image_sizes``)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from robobert.data import DataConfig, build_datasets
from robobert.data.resize import shrink_frames
from robobert.policy.vision import ImagePreprocessor


def test_shrink_matches_the_policy_float_resize_within_one_grey_level():
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (2, 200, 200, 3), dtype=np.uint8)
    small = shrink_frames(frames, 96)
    assert small.shape == (2, 96, 96, 3) and small.dtype == np.uint8
    pre = ImagePreprocessor((0.0, 0.0, 0.0), (1.0, 1.0, 1.0))  # identity normalisation: pixels in [0, 1]
    ref = pre(torch.from_numpy(frames), 96)
    got = pre(torch.from_numpy(small), 96)  # already 96: the policy does not resize again
    assert (got - ref).abs().max() <= 1.0 / 255 + 1e-6


def test_small_frames_pass_through_and_bad_shapes_are_named():
    frames = np.zeros((2, 84, 84, 3), np.uint8)
    assert shrink_frames(frames, 96) is frames and shrink_frames(frames, None) is frames
    with pytest.raises(ValueError, match=r"\(To, H, W, 3\)"):
        shrink_frames(np.zeros((2, 100, 100, 4), np.uint8), 50)


def test_datasets_deliver_images_at_the_configured_size(tmp_path):
    from robobert.data import SyntheticSpec, convert, make_calvin_dataset

    src = make_calvin_dataset(tmp_path / "calvin", SyntheticSpec(n_episodes=2, frames_per_episode=24, window=12,
                                                                 stride=12, static_size=64, gripper_size=24,
                                                                 full_keys=False))
    store = convert(src, tmp_path / "store", progress=False).path
    plain, _ = build_datasets(DataConfig(path=str(store), val_fraction=0.0))
    small, _ = build_datasets(DataConfig(path=str(store), val_fraction=0.0,
                                         image_sizes={"rgb_static": 32, "rgb_gripper": 32}))
    torch.manual_seed(0)
    a = plain[3]
    torch.manual_seed(0)
    b = small[3]
    assert tuple(b["images"]["rgb_static"].shape) == (2, 32, 32, 3)
    assert tuple(b["images"]["rgb_gripper"].shape) == (2, 24, 24, 3)  # not enlarged
    expected = shrink_frames(a["images"]["rgb_static"].numpy(), 32)
    assert np.array_equal(b["images"]["rgb_static"].numpy(), expected)
    assert torch.equal(a["actions"], b["actions"]) and a["instruction"] == b["instruction"]


def test_align_data_with_policy_asks_for_the_policy_input_sizes():
    from robobert.policy import make_preset
    from robobert.train import RunConfig, align_data_with_policy

    cfg = align_data_with_policy(RunConfig(policy=make_preset("tiny")))
    assert cfg.data.image_sizes == {"rgb_static": 96}
    paper = align_data_with_policy(RunConfig(policy=make_preset("paper")))
    assert paper.data.image_sizes == {"rgb_static": 224, "rgb_gripper": 224}
