"""Serving a trained policy to robots: the wire protocol, the websocket policy server (one session
per connected robot) and the thin latency-aware client.

``robobert.serve.protocol`` and ``robobert.serve.client`` need only numpy, msgpack and websockets;
the server side (``server``, ``engine``) imports torch when it is used.
"""

from robobert._lazy import lazy_exports

__getattr__, __dir__, __all__ = lazy_exports(__name__, {
    ".server": ["PolicyServer", "BackgroundServer"],
    ".engine": ["InferenceEngine"],
    ".config": ["ServeConfig"],
    ".session": ["RobotSession", "policy_info"],
    ".client": ["PolicyClient", "ChunkedController", "ServerError"],
})
