"""Serving a trained policy to robots: the wire protocol, the websocket policy server (one session
per connected robot) and the thin latency-aware client.

``robobert.serve.protocol`` and ``robobert.serve.client`` need only numpy, msgpack and websockets;
the server side (``server``, ``engine``) imports torch when it is used.
"""

from __future__ import annotations

from typing import Any

_LAZY = {
    "PolicyServer": "robobert.serve.server",
    "BackgroundServer": "robobert.serve.server",
    "InferenceEngine": "robobert.serve.engine",
    "ServeConfig": "robobert.serve.config",
    "PolicySpec": "robobert.serve.session",
    "RobotSession": "robobert.serve.session",
    "PolicyClient": "robobert.serve.client",
    "ChunkedController": "robobert.serve.client",
    "ServerError": "robobert.serve.client",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'robobert.serve' has no attribute {name!r}")
