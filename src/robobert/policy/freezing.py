"""What stays fixed while a policy trains, said as parts of the policy (not as a training recipe's stages).

    policy.freeze(Freezing(vision="leading"))   # the vision encoder's leading blocks frozen
    policy.freeze(Freezing())                   # everything trains that the policy config lets train

The training recipe maps its stages onto these (``robobert.train.config.STAGE_FREEZING``: the paper's
stage 1 is ``Freezing(vision="leading")``, stage 2 and ``direct`` are ``Freezing()``).
"""

from __future__ import annotations

import dataclasses
from typing import Literal

VISION_CHOICES = ("none", "leading")


@dataclasses.dataclass(frozen=True)
class Freezing:
    """Which parameters of the policy stay frozen (``requires_grad=False``, eval mode through ``train()``).

    ``vision``: ``"leading"`` freezes the vision encoder's embeddings, pre-norm and leading blocks, as many
    as ``vision.freeze_blocks`` names (default: all but the last block of the pretrained ViT and of a CNN
    that starts from grounding-pretrained weights, ``grounding.pretrained``; none of a CNN learnt from scratch,
    whose random weights have nothing to protect); ``"none"`` trains all of it (the
    ViT's post-norm trains only when ``vision.post_layernorm`` makes it shape the patch tokens).
    The text encoder is frozen in every freezing unless the policy config says ``text.trainable``; the
    language connector, the fusion, the grounding head and the action head always train.
    """

    vision: Literal["none", "leading"] = "none"

    def __post_init__(self) -> None:
        if self.vision not in VISION_CHOICES:
            raise ValueError(f"Freezing.vision must be one of {list(VISION_CHOICES)}, got {self.vision!r}")

