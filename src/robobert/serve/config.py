"""Settings of the policy server (``robobert serve``)."""

from __future__ import annotations

import dataclasses

from robobert.config import Config, require, require_image_size


@dataclasses.dataclass
class ServeConfig(Config):
    """How the policy server listens, authenticates, limits and batches.

    host / port: where to listen (localhost unless told otherwise; port 0 picks a free one).
    token: shared secret a robot must send in its ``hello``; None disables authentication.
    max_message_bytes: requests larger than this get a ``too_large`` error reply; a frame larger than
        ``transport_limit_factor`` times it is refused by the websocket layer (connection closed, code 1009).
    max_sessions: robots connected at once; further ones get a ``busy`` error and are closed.
    max_pending: connections that have not (yet) said a valid ``hello``, at once; further ones are closed
        at once (code 1013). Until its hello a connection may send frames of at most ``hello_max_bytes``
        (larger ones close it, code 1009) and must say hello within ``hello_timeout_s`` (else code 1008),
        so strangers cannot make the server hold ``max_message_bytes`` for each of many connections.
    control_period: seconds between two actions on the robot (default 1/30 s, CALVIN's 30 Hz); a robot
        may send its own in ``hello``. Chunk timestamps are ``obs_timestamp + i * control_period``.
    chunk_actions: actions returned per chunk: "n_action_steps" (Ta, the receding-horizon default) or
        "horizon" (all T - To + 1 future actions, for clients that re-plan early).
    max_batch: requests of different sessions run together in one forward pass, up to this many.
    batch_wait_s: how long the first request of a batch waits for company (0: take what is queued).
    binarize_gripper: set the gripper dimension (the policy's ``gripper_index``) to +-1 by sign.
    device: torch device of the policy.
    threads: torch CPU threads of the inference worker (None: torch's default). On a shared or busy CPU,
        1 gives steadier latency: oversubscribed thread pools turned 45 ms chunks into seconds here.
    seed: seed of the diffusion sampler's noise (None: not seeded).
    tls_cert / tls_key: PEM certificate chain and private key: serve ``wss://`` (TLS) instead of ``ws://``.
    image_sizes: camera -> (H, W) the robots send, where it differs from the sizes of the policy's
        demonstrations (``demonstrations.json``); the other cameras are expected at those. A size that
        differs from the demonstrations' is served with a warning.
    """

    host: str = "127.0.0.1"
    port: int = 8765
    token: str | None = None
    max_message_bytes: int = 16 * 1024 * 1024
    transport_limit_factor: int = 4
    max_sessions: int = 64
    max_pending: int = 16
    hello_max_bytes: int = 64 * 1024
    hello_timeout_s: float = 10.0
    control_period: float = 1.0 / 30.0
    chunk_actions: str = "n_action_steps"
    max_batch: int = 8
    batch_wait_s: float = 0.0
    binarize_gripper: bool = True
    device: str = "cpu"
    threads: int | None = None
    seed: int | None = 0
    tls_cert: str | None = None
    tls_key: str | None = None
    image_sizes: dict[str, tuple[int, int]] = dataclasses.field(default_factory=dict)

    @property
    def scheme(self) -> str:
        return "wss" if self.tls_cert else "ws"

    @property
    def is_loopback(self) -> bool:
        return self.host in ("localhost", "::1") or self.host.startswith("127.")

    def validate(self) -> None:
        require(bool(self.host), "ServeConfig.host is empty")
        require(0 <= self.port <= 65535, f"ServeConfig.port must be in 0..65535, got {self.port}")
        require(self.token is None or len(self.token.strip()) >= 1,
                "ServeConfig.token is empty: give a non-empty secret, or None for no authentication")
        require(self.max_message_bytes >= 1024, "ServeConfig.max_message_bytes must be at least 1024")
        require(self.transport_limit_factor >= 1, "ServeConfig.transport_limit_factor must be >= 1")
        require(self.max_sessions >= 1, "ServeConfig.max_sessions must be >= 1")
        require(self.max_pending >= 1, "ServeConfig.max_pending must be >= 1")
        require(1024 <= self.hello_max_bytes <= self.max_message_bytes,
                "ServeConfig.hello_max_bytes must lie between 1024 and max_message_bytes")
        require(0 < self.hello_timeout_s <= 600, "ServeConfig.hello_timeout_s must be in (0, 600] s")
        require(0 < self.control_period <= 10, f"ServeConfig.control_period must be in (0, 10] s, got {self.control_period}")
        require(self.chunk_actions in ("n_action_steps", "horizon"),
                f"ServeConfig.chunk_actions must be 'n_action_steps' or 'horizon', got {self.chunk_actions!r}")
        require(self.max_batch >= 1, "ServeConfig.max_batch must be >= 1")
        require(0 <= self.batch_wait_s <= 1, "ServeConfig.batch_wait_s must be in [0, 1] s")
        require(self.threads is None or self.threads >= 1, "ServeConfig.threads must be >= 1 or None")
        require((self.tls_cert is None) == (self.tls_key is None), "ServeConfig: give both tls_cert and tls_key, or neither")
        for cam, size in self.image_sizes.items():
            require_image_size(f"ServeConfig.image_sizes[{cam!r}]", size)
