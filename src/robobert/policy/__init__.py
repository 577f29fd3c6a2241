"""The RoboBERT policy: BERT + perceiver language connector, CLIP ViT (or a small CNN) patch tokens,
a transformer-decoder fusion with masked max-pooling, and a ConditionalUnet1D diffusion head.

    from robobert.policy import RoboBERTPolicy, make_preset
    policy = RoboBERTPolicy(make_preset("tiny"))
"""

from robobert.policy.configuration import (PRESETS, DiffusionConfig, FusionConfig, PolicyConfig, TextConfig,
                                           UnetConfig, VisionConfig, make_preset)
from robobert.policy.policy import RoboBERTPolicy
from robobert.policy.session import Session

__all__ = ["PRESETS", "PolicyConfig", "TextConfig", "VisionConfig", "FusionConfig", "UnetConfig",
           "DiffusionConfig", "make_preset", "RoboBERTPolicy", "Session"]
