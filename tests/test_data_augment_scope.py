"""The authors' stage-1 geometry (random resized crop, rotation) and the per-stage scope of every
augmentation, including what the ``paper`` recipe sets for ABCD and ABC."""

import pytest
import torch

from robobert.config import ConfigError
from robobert.data import AugmentConfig, Augmenter
from robobert.data.augment import crop_theta, rotation_theta, warp

OFF = AugmentConfig.none()


def _frames(b=4, to=2, h=16, w=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, to, h, w, 3, generator=g)


def test_crop_theta_identity_and_a_corner_crop():
    x = _frames()
    full = crop_theta(torch.ones(4, 2), torch.rand(4, 2, 2))
    torch.testing.assert_close(warp(x, full, torch.ones(4, 2, dtype=torch.bool), "bilinear"), x)
    # a quarter of the area at the top-left corner: the top-left 8x8 pixels blown up 2x
    corner = crop_theta(torch.full((4, 2), 0.25), torch.zeros(4, 2, 2))
    out = warp(x, corner, torch.ones(4, 2, dtype=torch.bool), "bilinear", "border")
    up = torch.nn.functional.interpolate(x[:, :, :8, :8].flatten(0, 1).movedim(-1, 1), scale_factor=2,
                                         mode="bilinear", align_corners=False).movedim(1, -1).view_as(x)
    # the last output row / column interpolates towards pixel 8, just outside the crop; the rest is exact
    torch.testing.assert_close(out[:, :, :15, :15], up[:, :, :15, :15], atol=1e-5, rtol=0)


def test_rotation_by_90_degrees_is_an_exact_turn_and_unselected_frames_stay():
    x = _frames(h=8, w=8)
    apply = torch.tensor([[True, False]] * 4)
    out = warp(x, rotation_theta(torch.full((4, 2), 90.0), 8, 8), apply, "nearest")
    turned = torch.rot90(x[:, 0], 1, dims=(1, 2))
    assert torch.equal(out[:, 0], turned) or torch.equal(out[:, 0], torch.rot90(x[:, 0], -1, dims=(1, 2)))
    assert torch.equal(out[:, 1], x[:, 1])


def test_augmenter_crop_and_rotation_change_frames_independently():
    batch = {"images": {"rgb_static": (_frames(b=8) * 255).to(torch.uint8)}, "actions": torch.zeros(8, 16, 7)}
    g = torch.Generator().manual_seed(1)
    crop = Augmenter(OFF.replace(resized_crop=True, resized_crop_prob=1.0)).images(batch, g)["images"]["rgb_static"]
    src = batch["images"]["rgb_static"].float() / 255
    assert not torch.allclose(crop, src)
    # the authors draw a crop per image: the two frames of a window get different crops
    assert any(not torch.allclose(crop[i, 0] - src[i, 0], crop[i, 1] - src[i, 1]) for i in range(8))
    rot = Augmenter(OFF.replace(rotate=True, rotate_prob=1.0, rotate_degrees=15.0)).images(batch, g)
    r = rot["images"]["rgb_static"]
    assert r.shape == src.shape and not torch.allclose(r, src)
    assert (r == 0).all(dim=-1).any()  # corners rotated in from outside are black
    none = Augmenter(OFF.replace(rotate=True, rotate_prob=0.0, resized_crop=True, resized_crop_prob=0.0)).images(
        batch, g)["images"]["rgb_static"]
    assert torch.equal(none, src)


def test_scope_switches_augmentations_off_outside_their_stages():
    cfg = AugmentConfig(mixup=True, salt_pepper=True, resized_crop=True,
                        scope={"mixup": ("stage2",), "resized_crop": ("stage1",)})
    assert cfg.for_stage("stage1").mixup is False and cfg.for_stage("stage1").resized_crop is True
    assert cfg.for_stage("stage2").mixup is True and cfg.for_stage("stage2").resized_crop is False
    assert cfg.for_stage("stage2").salt_pepper and cfg.for_stage("stage1").salt_pepper  # unscoped: everywhere
    with pytest.raises(ConfigError, match="unknown augmentation"):
        AugmentConfig(scope={"blur": ("stage1",)})
    with pytest.raises(ConfigError, match="unknown stage"):
        AugmentConfig(scope={"mixup": ("stage3",)})
    assert AugmentConfig.from_dict(cfg.to_dict()) == cfg  # the scope round-trips through run_config.json


@pytest.mark.parametrize("split", ["ABCD", "ABC"])
def test_paper_augment_is_the_authors_scope(split):
    from robobert.train.config import paper_augment

    cfg = paper_augment(split)
    s1, s2 = cfg.for_stage("stage1"), cfg.for_stage("stage2")
    assert s1.resized_crop and s1.resized_crop_scale == 0.85 and not s2.resized_crop
    assert s1.color_jitter and s2.color_jitter and not s1.translate and not s2.translate
    assert s2.salt_pepper
    if split == "ABCD":
        assert s1.rotate and s1.rotate_degrees == 15 and s1.salt_pepper
        assert not s1.mixup and not s2.mixup
    else:
        assert not s1.rotate and not s1.salt_pepper  # no salt-and-pepper in stage 1 of ABC
        assert s2.mixup and not s1.mixup  # mixup only in stage 2 of ABC
