"""The thin robot-side client of the policy server: numpy + msgpack + websockets, no torch.

Two layers:

* :class:`PolicyClient`: one connection, blocking calls: ``infer`` (a chunk of timestamped actions),
  ``act`` (one action from the server's queue), ``reset``, ``ping``.
* :class:`ChunkedController`: latency-aware execution on top of it. The control loop calls
  ``observe(images, proprio, t)`` every tick and ``action(t)``; the controller keeps the queue of
  timestamped actions, drops those whose time has passed, and asks for the next chunk in a background
  thread while enough of the current one is left to cover the measured round trip (asynchronous
  inference), so the robot does not stall between chunks.

Timestamps are seconds on the robot's clock (whatever ``clock`` the controller uses): the server
only adds multiples of the control period to the observation's timestamp, so no clock
synchronisation is needed.
"""

from __future__ import annotations

import collections
import dataclasses
import ssl
import threading
import time
from typing import Any, Callable

import numpy as np

from robobert.serve import protocol as P


class ServerError(RuntimeError):
    """The server answered with an ``error`` reply; ``code`` is one of the protocol's error codes."""

    def __init__(self, code: str, message: str):
        super().__init__(f"[{code}] {message}")
        self.code = code
        self.message = message


@dataclasses.dataclass
class Chunk:
    """actions ``(n, A)`` float32, timestamps ``(n,)`` float64 (when each is due), and bookkeeping."""

    actions: np.ndarray
    timestamps: np.ndarray
    obs_timestamp: float
    inference_s: float
    round_trip_s: float
    chunk_index: int


def _as_frames(images: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {cam: np.ascontiguousarray(img) for cam, img in images.items()}


class PolicyClient:
    """A connection to ``robobert serve``; ``with PolicyClient(url, token=...) as c: c.infer(...)``.

    ``url`` is ``ws://host:port`` or ``wss://host:port`` (TLS; ``ca_file`` names the PEM file that signs
    a private or self-signed server certificate).

    One request at a time per connection (calls from several threads are serialised).

    ``connect_attempts`` > 1 makes :meth:`connect` wait for a server that is not up yet: a refused or
    timed-out connection is tried again after ``retry_delay`` seconds, up to that many attempts. An
    error reply (a wrong token, a full server) is never retried, and a connection lost mid-session is
    not silently re-opened (the server's history of that robot is gone with it): reconnect and
    ``reset`` explicitly.
    """

    def __init__(self, url: str, token: str | None = None, instruction: str | None = None,
                 control_period: float | None = None, timeout: float = 60.0,
                 max_message_bytes: int = 64 * 1024 * 1024, ca_file: str | None = None,
                 connect_attempts: int = 1, retry_delay: float = 1.0):
        if connect_attempts < 1:
            raise ValueError(f"connect_attempts must be >= 1, got {connect_attempts}")
        if retry_delay < 0:
            raise ValueError(f"retry_delay must be >= 0, got {retry_delay}")
        self.connect_attempts = connect_attempts
        self.retry_delay = retry_delay
        self.url = url
        self.ca_file = ca_file
        self.token = token
        self.timeout = timeout
        self._instruction = instruction
        self._control_period = control_period
        self._max = max_message_bytes
        self._ws = None
        self._lock = threading.Lock()
        self._next_id = 0
        self.info: dict[str, Any] = {}

    # -- connection ----------------------------------------------------------------------------
    def connect(self) -> "PolicyClient":
        from websockets.sync.client import connect

        # entered as a context manager (closed by close()), as websockets >= 17.1 asks of connect()
        kwargs: dict[str, Any] = {}
        if self.url.startswith("wss://") and self.ca_file:  # a private CA or a self-signed server certificate
            kwargs["ssl"] = ssl.create_default_context(cafile=self.ca_file)
        for attempt in range(1, self.connect_attempts + 1):
            try:
                self._ws = connect(self.url, max_size=self._max, compression=None, open_timeout=self.timeout,
                                   close_timeout=5, **kwargs).__enter__()
                break
            except OSError as e:  # refused, unreachable, timed out (TimeoutError is an OSError)
                # TLS / certificate failures are OSErrors too, but waiting will not fix them
                if isinstance(e, ssl.SSLError) or attempt == self.connect_attempts:
                    if attempt > 1:
                        e.add_note(f"{self.url}: gave up after {attempt} connection attempts")
                    raise
                time.sleep(self.retry_delay)
        msg: dict[str, Any] = {"type": "hello", "protocol": P.PROTOCOL_VERSION}
        if self.token is not None:
            msg["token"] = self.token
        if self._instruction is not None:
            msg["instruction"] = self._instruction
        if self._control_period is not None:
            msg["control_period"] = self._control_period
        try:
            self.info = self.request(msg)
        except BaseException:
            self.close()
            raise
        return self

    def close(self) -> None:
        if self._ws is not None:
            self._ws.close()
            self._ws = None

    def __enter__(self) -> "PolicyClient":
        return self.connect()

    def __exit__(self, *exc: Any) -> None:
        self.close()

    @property
    def spec(self) -> dict[str, Any]:
        """The policy's cameras, action_dim, n_obs_steps, horizon, n_action_steps, proprio_dim."""
        return self.info["policy"]

    @property
    def control_period(self) -> float:
        return float(self.info["control_period"])

    # -- requests ------------------------------------------------------------------------------
    def send_raw(self, payload: bytes | str) -> dict[str, Any]:
        """Send bytes as they are and return the decoded reply (raises :class:`ServerError` on error)."""
        if self._ws is None:
            raise RuntimeError("not connected: call connect() or use the client as a context manager")
        with self._lock:
            self._ws.send(payload)
            reply = P.decode(self._ws.recv(timeout=self.timeout))
        if reply.get("type") == "error":
            raise ServerError(str(reply.get("code")), str(reply.get("message")))
        return reply

    def request(self, msg: dict[str, Any]) -> dict[str, Any]:
        """Send one request map (an ``id`` is added) and return the reply map."""
        self._next_id += 1
        return self.send_raw(P.encode({**msg, "id": self._next_id}))

    @staticmethod
    def observation(images: dict[str, np.ndarray], proprio: np.ndarray | None = None,
                    timestamps: Any = None) -> dict[str, Any]:
        """The ``observation`` map: images camera -> ``(H, W, 3)`` or ``(k, H, W, 3)`` uint8,
        proprio ``(P,)`` or ``(k, P)``, timestamps a float or ``(k,)`` seconds."""
        obs: dict[str, Any] = {"images": _as_frames(images)}
        if proprio is not None:
            obs["proprio"] = np.asarray(proprio, dtype=np.float32)
        if timestamps is not None:
            obs["timestamps"] = np.asarray(timestamps, dtype=np.float64).reshape(-1)
        return obs

    def infer(self, images: dict[str, np.ndarray], proprio: np.ndarray | None = None,
              timestamps: Any = None, instruction: str | None = None) -> Chunk:
        """A chunk of actions for the newest frame of ``images`` (and the session's history)."""
        msg: dict[str, Any] = {"type": "infer", "observation": self.observation(images, proprio, timestamps)}
        if instruction is not None:
            msg["instruction"] = instruction
        t0 = time.perf_counter()
        r = self.request(msg)
        return Chunk(np.asarray(r["actions"], dtype=np.float32), np.asarray(r["timestamps"], dtype=np.float64),
                     float(r["obs_timestamp"]), float(r["inference_s"]), time.perf_counter() - t0,
                     int(r["chunk_index"]))

    def act(self, images: dict[str, np.ndarray], proprio: np.ndarray | None = None,
            timestamp: float | None = None, instruction: str | None = None) -> np.ndarray:
        """One action ``(A,)``, from the session's queue on the server (re-planned when it runs dry)."""
        msg: dict[str, Any] = {"type": "act", "observation": self.observation(images, proprio, timestamp)}
        if instruction is not None:
            msg["instruction"] = instruction
        return np.asarray(self.request(msg)["action"], dtype=np.float32)

    def reset(self, instruction: str | None = None) -> None:
        """Clear the session's history and queue on the server (call before each new task)."""
        msg: dict[str, Any] = {"type": "reset"}
        if instruction is not None:
            msg["instruction"] = instruction
        self.request(msg)

    def ping(self) -> float:
        """Round-trip time of an empty request, seconds."""
        t0 = time.perf_counter()
        self.request({"type": "ping"})
        return time.perf_counter() - t0


class ChunkedController:
    """Latency-aware action execution: a queue of timestamped actions refilled asynchronously.

    Call ``observe(images, proprio, t)`` once per control tick with the newest camera frames, then
    ``action(t)`` for the action to execute at time ``t`` (robot clock, seconds). Actions due more than
    half a control period before ``t`` are dropped. When what is left of the queue covers less than
    the expected round trip (a running estimate, plus ``margin_s``), the next chunk is requested in a
    background thread with the last ``n_obs_steps`` frames; when it arrives it replaces the queued
    actions from its first timestamp on. Only when the queue is empty does ``action`` block.
    """

    def __init__(self, client: PolicyClient, instruction: str | None = None, margin_s: float = 0.0,
                 clock: Callable[[], float] = time.monotonic, asynchronous: bool = True):
        self.client = client
        self.instruction = instruction
        self.margin_s = margin_s
        self.clock = clock
        self.asynchronous = asynchronous
        self.period = client.control_period
        self.n_obs = int(client.spec["n_obs_steps"])
        self._frames: collections.deque = collections.deque(maxlen=self.n_obs)
        self._queue: collections.deque[tuple[float, np.ndarray]] = collections.deque()
        self._lock = threading.Lock()
        self._inflight: threading.Thread | None = None
        self._error: BaseException | None = None
        self._latency: float | None = None
        self.stats = {"chunks": 0, "dropped": 0, "blocked": 0, "executed": 0}

    # -- inputs --------------------------------------------------------------------------------
    def observe(self, images: dict[str, np.ndarray], proprio: np.ndarray | None = None,
                t: float | None = None) -> None:
        """Record the newest frame (``(H, W, 3)`` uint8 per camera) taken at time ``t``."""
        t = self.clock() if t is None else t
        frame = ({cam: np.array(img, copy=True) for cam, img in images.items()},
                 None if proprio is None else np.asarray(proprio, dtype=np.float32), float(t))
        with self._lock:
            self._frames.append(frame)

    def reset(self, instruction: str | None = None) -> None:
        """New task: wait for a request in flight, clear queue, history and the server's session."""
        self._wait()
        with self._lock:
            self._queue.clear()
            self._frames.clear()
        if instruction is not None:
            self.instruction = instruction
        self.client.reset(self.instruction)

    @property
    def expected_latency(self) -> float:
        """Running estimate of a chunk's round trip (s)."""
        return self._latency if self._latency is not None else 0.0

    # -- the control tick ----------------------------------------------------------------------
    def action(self, t: float | None = None) -> np.ndarray:
        """The action due at time ``t`` (default: ``clock()``); requests the next chunk ahead of time."""
        t = self.clock() if t is None else t
        self._raise_pending()
        if self._inflight is not None and not self._inflight.is_alive():
            self._wait()
            self._raise_pending()
        action = self._pop_due(t)
        if action is None:  # queue dry: wait for the chunk in flight, else ask now
            self.stats["blocked"] += 1
            self._wait()
            self._raise_pending()
            action = self._pop_due(t)
            if action is None:
                self._request()
                self._raise_pending()
                action = self._pop_due(t, allow_late=True)
        if self.asynchronous and self._inflight is None and self._needs_refill(t):
            self._start_async()
        self.stats["executed"] += 1
        return action

    def _raise_pending(self) -> None:
        if self._error is not None:
            err, self._error = self._error, None
            raise err

    def _needs_refill(self, t: float) -> bool:
        with self._lock:
            if not self._queue:
                return True
            left = self._queue[-1][0] - t
        return left <= self.expected_latency + self.margin_s + self.period

    def _pop_due(self, t: float, allow_late: bool = False) -> np.ndarray | None:
        with self._lock:
            while self._queue and self._queue[0][0] < t - 0.5 * self.period:
                if allow_late and len(self._queue) == 1:
                    break
                self._queue.popleft()
                self.stats["dropped"] += 1
            if not self._queue:
                return None
            return self._queue.popleft()[1]

    # -- requests ------------------------------------------------------------------------------
    def _request(self) -> None:
        with self._lock:
            frames = list(self._frames)
        if not frames:
            raise RuntimeError("ChunkedController.action() before any observe()")
        cams = frames[0][0].keys()
        images = {cam: np.stack([f[0][cam] for f in frames]) for cam in cams}
        proprio = None if frames[0][1] is None else np.stack([f[1] for f in frames])
        stamps = np.asarray([f[2] for f in frames], dtype=np.float64)
        try:
            chunk = self.client.infer(images, proprio, stamps, instruction=self.instruction)
        except BaseException as e:  # surfaced by the next action() call
            self._error = e
            return
        rtt = chunk.round_trip_s
        self._latency = rtt if self._latency is None else 0.7 * self._latency + 0.3 * rtt
        with self._lock:
            first = chunk.timestamps[0]
            while self._queue and self._queue[-1][0] >= first - 0.5 * self.period:
                self._queue.pop()
            self._queue.extend(zip(chunk.timestamps.tolist(), chunk.actions))
            self.stats["chunks"] += 1

    def _start_async(self) -> None:
        self._inflight = threading.Thread(target=self._request, name="robobert-chunk", daemon=True)
        self._inflight.start()

    def _wait(self) -> None:
        if self._inflight is not None:
            self._inflight.join()
            self._inflight = None

    def close(self) -> None:
        self._wait()
