"""Imports of optional dependencies with an error that says what to install."""

from __future__ import annotations

import importlib
from types import ModuleType


class MissingDependency(ImportError):
    pass


def require_module(name: str, extra: str, purpose: str) -> ModuleType:
    """Import ``name`` or raise an ImportError naming the pip extra that provides it."""
    try:
        return importlib.import_module(name)
    except ImportError as e:
        raise MissingDependency(
            f"{purpose} needs the '{name}' package: pip install 'robobert[{extra}]' (or pip install {name})"
        ) from e
