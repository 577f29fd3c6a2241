"""Lazy package exports: a package ``__init__`` names what it offers without importing it.

Importing ``robobert.data`` (or any area) then costs nothing until a name is used, so a module that
needs one helper does not pull in torch, PyBullet or matplotlib, and modules can import each other at
the top of the file::

    from robobert._lazy import lazy_exports
    __getattr__, __dir__, __all__ = lazy_exports(__name__, {".augment": ["Augmenter"], ".store": ["Store"]})
"""

from __future__ import annotations

import importlib
from typing import Any, Callable, Iterable, Mapping


def lazy_exports(package: str, modules: Mapping[str, Iterable[str]]
                 ) -> tuple[Callable[[str], Any], Callable[[], list[str]], list[str]]:
    """``(__getattr__, __dir__, __all__)`` for ``package``: each name of ``modules[module]`` is imported
    from ``module`` (relative to ``package`` when it starts with a dot) on first access, then cached in
    the package's namespace."""
    where: dict[str, str] = {}
    for sub, names in modules.items():
        for name in names:
            if name in where:
                raise ValueError(f"{package}: {name!r} exported by both {where[name]} and {sub}")
            where[name] = sub
    namespace = importlib.import_module(package).__dict__
    for name, module in where.items():
        if module.rsplit(".", 1)[-1] == name:  # once imported, the submodule would shadow the name:
            namespace[name] = getattr(importlib.import_module(module, package), name)  # resolve it now

    def __getattr__(name: str) -> Any:
        if name not in where:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(where[name], package), name)
        namespace[name] = value
        return value

    def __dir__() -> list[str]:
        return sorted(set(namespace) | set(where))

    return __getattr__, __dir__, sorted(where)
