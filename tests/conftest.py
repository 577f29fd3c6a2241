"""Fixtures shared by the test modules: tiny random text and vision encoders saved once per session."""

from __future__ import annotations

from pathlib import Path

import pytest

from robobert.policy.testing import make_tiny_bert, make_tiny_clip


@pytest.fixture(scope="session")
def bert(tmp_path_factory) -> Path:
    """A random 2-layer BERT folder (32 wide) with its word-level tokenizer, for ``text_encoder_path``."""
    return make_tiny_bert(tmp_path_factory.mktemp("bert"))


@pytest.fixture(scope="session")
def clip(tmp_path_factory) -> Path:
    """A random 2-layer CLIP ViT folder (32 px images, 8 px patches), for ``VisionConfig.model``."""
    return make_tiny_clip(tmp_path_factory.mktemp("clip"))
