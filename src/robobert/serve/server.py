"""The policy server: a websocket endpoint that robots' control loops talk to (``robobert serve``).

The policy is loaded once; each connection is one robot with its own :class:`RobotSession`. Every
message is decoded and validated before it reaches the policy (see :mod:`robobert.serve.protocol`);
anything wrong gets an ``error`` reply and the connection keeps working, and no request can stop the
server: an exception in one connection's handler ends at most that connection.
"""

from __future__ import annotations

import asyncio
import hmac
import logging
import threading
import time
from typing import Any

import numpy as np

from robobert.serve import protocol as P
from robobert.serve.config import ServeConfig
from robobert.serve.engine import InferenceEngine
from robobert.serve.session import RobotSession, policy_info

log = logging.getLogger(__name__)

MAX_AUTH_FAILURES = 3


class PolicyServer:
    """Serve ``policy`` (a ``RoboBERTPolicy`` or anything with its ``config`` and ``predict_chunk``).

    ``await server.start()`` binds; ``server.port`` is then the port actually bound (useful with
    port 0); ``await server.wait_closed()`` serves until ``close()``.
    """

    def __init__(self, policy: Any, cfg: ServeConfig | None = None):
        self.cfg = cfg or ServeConfig()
        self.engine = InferenceEngine(policy, self.cfg)
        self.config = self.engine.config  # the policy's PolicyConfig
        self.sessions: dict[int, RobotSession] = {}
        self.errors_sent = 0
        self.pending = 0        # connections that have not said a valid hello yet
        self.pending_refused = 0
        self._server = None
        self.port: int | None = None

    # -- lifecycle -----------------------------------------------------------------------------
    async def start(self) -> "PolicyServer":
        from websockets.asyncio.server import serve

        context = None
        if self.cfg.tls_cert:
            import ssl

            context = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
            try:
                context.load_cert_chain(self.cfg.tls_cert, self.cfg.tls_key)
            except (OSError, ssl.SSLError) as e:
                raise OSError(f"cannot load the TLS certificate {self.cfg.tls_cert} / key {self.cfg.tls_key}: {e}") from e
            # No TLS 1.3 session tickets: the tickets arrive after the handshake, while a threaded client (the
            # websockets sync client PolicyClient uses) reads on one thread and sends its HTTP upgrade on
            # another; under CPU load that stalled about 1 connection in 230 until the 10 s opening timeout
            # dropped it (benchmarks/serve_tls_connect.py). A robot reconnects rarely; resuming is not needed.
            context.num_tickets = 0
        if not self.cfg.is_loopback and (self.cfg.token is None or context is None):
            log.warning("listening on %s %s: anyone who can reach this address can %s", self.cfg.host,
                        "without a token" if self.cfg.token is None else "without TLS",
                        "drive the policy" if self.cfg.token is None else "read the token and the camera frames")
        self.engine.start()
        self._server = await serve(
            self._handle, self.cfg.host, self.cfg.port, ssl=context,
            max_size=self.cfg.hello_max_bytes,  # raised to the full limit once a connection said hello
            compression=None, ping_interval=20, ping_timeout=60,
        )
        self.port = self._server.sockets[0].getsockname()[1]
        log.info("serving %s on %s (token %s)", self.config.cameras, self.url, "required" if self.cfg.token else "off")
        return self

    @property
    def url(self) -> str:
        """``ws://host:port`` (``wss://`` with TLS) once started."""
        host = f"[{self.cfg.host}]" if ":" in self.cfg.host else self.cfg.host
        return f"{self.cfg.scheme}://{host}:{self.port}"

    async def wait_closed(self) -> None:
        assert self._server is not None
        await self._server.wait_closed()

    def close(self) -> None:
        if self._server is not None:
            self._server.close()
        self.engine.stop()

    def hello_reply(self, session: RobotSession, rid: int | None) -> dict[str, Any]:
        return {
            "type": "hello", "id": rid, "session": session.id, "protocol": P.PROTOCOL_VERSION,
            "policy": policy_info(self.config, self.engine.camera_sizes.sizes), "control_period": session.control_period,
            "chunk_length": self.engine.chunk_length, "max_message_bytes": self.cfg.max_message_bytes,
            "instruction": session.instruction,
        }

    # -- one connection ------------------------------------------------------------------------
    async def _handle(self, ws) -> None:
        if self.pending >= self.cfg.max_pending:
            self.pending_refused += 1
            await ws.close(1013, "too many connections waiting to say hello")
            return
        self.pending += 1
        session: RobotSession | None = None
        auth_failures = 0
        deadline = asyncio.get_running_loop().time() + self.cfg.hello_timeout_s
        try:
            while True:
                raw = await self._next_message(ws, None if session else deadline)
                if raw is None:
                    break
                rid = None
                try:
                    msg = P.decode(raw, max_bytes=self.cfg.max_message_bytes)
                    if isinstance(msg.get("id"), int) and not isinstance(msg.get("id"), bool):
                        rid = msg["id"]
                    req = P.parse_request(msg, max_frames=self.config.n_obs_steps)
                    if req.type == "hello":
                        if self.cfg.token is not None and not (
                                isinstance(req.token, str)
                                and hmac.compare_digest(req.token.encode(), self.cfg.token.encode())):
                            auth_failures += 1
                            raise P.ProtocolError(P.UNAUTHORIZED, "missing or wrong token")
                        if session is None:
                            if len(self.sessions) >= self.cfg.max_sessions:
                                await ws.send(P.encode(P.error_message(
                                    P.BUSY, f"server holds its maximum of {self.cfg.max_sessions} sessions", rid)))
                                await ws.close(1013, "too many sessions")
                                return
                            session = RobotSession(self.config, req.control_period or self.cfg.control_period,
                                                   req.instruction, self.engine.camera_sizes.sizes)
                            self.sessions[session.id] = session
                            self.pending -= 1
                            ws.protocol.max_message_size = self.cfg.max_message_bytes * self.cfg.transport_limit_factor
                            log.info("session %d opened from %s", session.id, ws.remote_address)
                        else:
                            session.reset(req.instruction)
                            if req.control_period:
                                session.control_period = req.control_period
                        reply = self.hello_reply(session, rid)
                    elif session is None:
                        raise P.ProtocolError(P.UNAUTHORIZED, "send 'hello' (with the token, if any) first")
                    else:
                        session.requests += 1
                        reply = await self._dispatch(session, req)
                except P.ProtocolError as e:
                    self.errors_sent += 1
                    await ws.send(P.encode(P.error_message(e.code, e.message, rid)))
                    if e.code == P.UNAUTHORIZED and auth_failures >= MAX_AUTH_FAILURES:
                        await ws.close(1008, "too many failed authentications")
                        return
                    continue
                except Exception as e:  # the policy failed: tell the robot, keep serving
                    log.exception("request failed")
                    self.errors_sent += 1
                    await ws.send(P.encode(P.error_message(P.INTERNAL, f"{type(e).__name__}: {e}", rid)))
                    continue
                await ws.send(P.encode(reply))
        except Exception as e:  # connection dropped, message over the transport limit, ...
            log.info("connection closed: %s", e)
        finally:
            if session is not None:
                self.sessions.pop(session.id, None)
                log.info("session %d closed", session.id)
            else:
                self.pending -= 1

    async def _next_message(self, ws, deadline: float | None) -> Any:
        """The next message, or None when the connection closed; before hello (``deadline`` set) a
        connection that stays silent past the deadline is closed (code 1008)."""
        from websockets.exceptions import ConnectionClosed

        try:
            if deadline is None:
                return await ws.recv()
            timeout = max(0.0, deadline - asyncio.get_running_loop().time())
            try:
                return await asyncio.wait_for(ws.recv(), timeout)
            except asyncio.TimeoutError:
                await ws.close(1008, f"no hello within {self.cfg.hello_timeout_s:g} s")
                return None
        except ConnectionClosed:
            return None

    async def _dispatch(self, session: RobotSession, req: P.Request) -> dict[str, Any]:
        if req.type == "ping":
            return {"type": "pong", "id": req.id, "server_time": time.time()}
        if req.type == "reset":
            session.reset(req.instruction)
            return {"type": "reset", "id": req.id, "instruction": session.instruction}
        assert req.observation is not None
        session.set_instruction(req.instruction)
        instruction = session.require_instruction()
        obs_t = session.add(req.observation)
        if req.type == "infer":
            t0 = time.perf_counter()
            actions = await self._plan(session, instruction)
            return {
                "type": "chunk", "id": req.id, "actions": actions,
                "timestamps": session.timestamps_for(obs_t, len(actions)), "obs_timestamp": obs_t,
                "control_period": session.control_period, "chunk_index": session.chunks_served,
                "inference_s": time.perf_counter() - t0, "instruction": instruction,
            }
        # act: one action from the server-side queue, re-planned when it runs dry; actions due more than
        # half a control period before this observation are stale and dropped first
        dropped = session.drop_stale(obs_t)
        replanned = False
        if not session.queue:
            actions = await self._plan(session, instruction)
            session.enqueue(actions, session.timestamps_for(obs_t, len(actions)))
            replanned = True
        stamp, action = session.pop_action()
        return {"type": "action", "id": req.id, "action": action, "timestamp": stamp, "replanned": replanned,
                "dropped": dropped, "queued": len(session.queue), "instruction": instruction}

    async def _plan(self, session: RobotSession, instruction: str) -> np.ndarray:
        images, proprio, _ = session.window()
        fut = self.engine.submit(images, instruction, proprio)
        actions = await asyncio.wrap_future(fut)
        session.chunks_served += 1
        return actions


async def serve_forever(policy: Any, cfg: ServeConfig, ready: Any = None) -> None:
    """Run a :class:`PolicyServer` until cancelled; ``ready(server)`` is called once it listens."""
    server = PolicyServer(policy, cfg)
    await server.start()
    if ready is not None:
        ready(server)
    try:
        await server.wait_closed()
    finally:
        server.close()


class BackgroundServer:
    """A :class:`PolicyServer` on its own event loop in a daemon thread (benchmarks, notebooks, tests).

    ``with BackgroundServer(policy, cfg) as srv: PolicyClient(srv.url)...``
    """

    def __init__(self, policy: Any, cfg: ServeConfig | None = None):
        self.server = PolicyServer(policy, cfg)
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="robobert-server", daemon=True)

    @property
    def url(self) -> str:
        return self.server.url

    def start(self) -> "BackgroundServer":
        self._thread.start()
        asyncio.run_coroutine_threadsafe(self.server.start(), self._loop).result(timeout=30)
        return self

    def stop(self) -> None:
        async def _close() -> None:
            self.server.close()
            if self.server._server is not None:
                await self.server._server.wait_closed()

        asyncio.run_coroutine_threadsafe(_close(), self._loop).result(timeout=30)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(timeout=30)

    def __enter__(self) -> "BackgroundServer":
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()
