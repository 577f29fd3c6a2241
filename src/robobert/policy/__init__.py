"""The RoboBERT policy: BERT + perceiver language connector, CLIP ViT (or a small CNN) patch tokens,
a transformer-decoder fusion with masked max-pooling, and a ConditionalUnet1D diffusion head.

    from robobert.policy import RoboBERTPolicy, make_preset
    policy = RoboBERTPolicy(make_preset("tiny"))
"""

from robobert._lazy import lazy_exports

__getattr__, __dir__, __all__ = lazy_exports(__name__, {
    ".configuration": ["PRESETS", "DiffusionConfig", "FusionConfig", "PolicyConfig", "TextConfig",
        "UnetConfig", "VisionConfig", "make_preset"],
    ".freezing": ["Freezing"],
    ".policy": ["RoboBERTPolicy"],
    ".session": ["Session"],
})
