"""The conv encoder's stride-4 stem (``vision.conv_stem_stride=4``): 4x4 patches in place of the 5x5
stride-2 first block, so that no layer runs at the image's full or half resolution. Not in the paper
(its ViT patchifies at 32); an option of the CPU presets."""

from __future__ import annotations

import pytest
import torch

from robobert.config import ConfigError
from robobert.policy.configuration import VisionConfig
from robobert.policy.vision import ConvPatchEncoder

torch.set_num_threads(1)


def _encoder(stem: int, channels: tuple[int, ...]) -> ConvPatchEncoder:
    torch.manual_seed(0)
    return ConvPatchEncoder(VisionConfig(backbone="conv", pretrained=False, image_size=None, conv_channels=channels,
                                         conv_dim=16, conv_stem_stride=stem))


@pytest.mark.parametrize("size", [96, 84])
def test_the_stride_4_stem_gives_the_grid_of_one_stride_2_block_more(size):
    """At the play table's camera sizes, 3 blocks after a stride-4 stem make the token grid of 4 stride-2
    blocks (6x6), and the first feature map is already a quarter of the image."""
    x = torch.rand(2, 3, size, size)
    plain, stem = _encoder(2, (8, 8, 16, 16)), _encoder(4, (8, 16, 16))
    assert plain(x).shape == stem(x).shape == (2, 36, 16)
    first = stem.blocks[0][0]
    assert (first.kernel_size, first.stride) == ((4, 4), (4, 4))
    assert stem.blocks[0](x).shape[-2:] == (size // 4, size // 4)


def test_every_pixel_of_a_patch_reaches_its_token():
    """Non-overlapping patches: a change inside one 4x4 patch moves that patch's feature and no other's."""
    enc = _encoder(4, (8,))
    x = torch.rand(1, 3, 16, 16)
    y = x.clone()
    y[0, :, 5, 6] += 1.0  # inside patch (1, 1)
    diff = (enc.blocks[0][0](y) - enc.blocks[0][0](x)).abs().sum(1)[0]
    assert diff[1, 1] > 0 and diff.sum() == diff[1, 1]


def test_other_stem_strides_are_refused_by_name():
    with pytest.raises(ConfigError, match="conv_stem_stride"):
        VisionConfig(backbone="conv", conv_stem_stride=3)
