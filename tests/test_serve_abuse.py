"""Strangers cannot switch authentication off by accident, nor make the server hold memory before hello."""

from __future__ import annotations

import contextlib
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from robobert.client import PolicyClient
from robobert.config import ConfigError
from robobert.serve import protocol as P
from robobert.serve.config import ServeConfig
from robobert.serve.server import BackgroundServer

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    from test_serve_server import make_checkpoint

    return make_checkpoint(tmp_path_factory.mktemp("abuse") / "ckpt")


@pytest.fixture(scope="module")
def policy(checkpoint):
    from robobert.policy import RoboBERTPolicy

    return RoboBERTPolicy.from_pretrained(checkpoint)


@pytest.mark.parametrize("how", ["option", "variable"])
def test_an_empty_token_is_refused_not_read_as_no_token(checkpoint, how):
    import os

    env = dict(os.environ)
    args = [sys.executable, "-m", "robobert.cli", "serve", str(checkpoint), "--port", "0"]
    if how == "option":
        args += ["--token", ""]
    else:
        env["ROBOBERT_SERVE_TOKEN"] = " "
    r = subprocess.run(args, capture_output=True, text=True, timeout=120, env=env)
    assert r.returncode == 2 and "is empty" in r.stderr and r.stderr.count("\n") == 1
    with pytest.raises(ConfigError, match="token is empty"):
        ServeConfig(token="")


def _closed_code(ws) -> int:
    with pytest.raises(ConnectionClosed) as e:
        for _ in range(3):
            ws.recv(timeout=10)
    return e.value.rcvd.code if e.value.rcvd else -1


def _wait_until(cond, timeout: float = 10.0) -> None:
    t0 = time.monotonic()
    while not cond():
        assert time.monotonic() - t0 < timeout, "condition not reached"
        time.sleep(0.02)


def test_before_hello_frames_are_small_and_connections_are_capped_and_timed(policy):
    cfg = ServeConfig(port=0, max_pending=2, hello_timeout_s=1.5, hello_max_bytes=4096)
    with BackgroundServer(policy, cfg) as srv, contextlib.ExitStack() as stack:
        big = stack.enter_context(connect(srv.url, max_size=None, open_timeout=10))
        try:
            big.send(b"\x00" * 100_000)
        except ConnectionClosed:
            pass
        assert _closed_code(big) == 1009  # message too big: the frame is refused before it is buffered
        a, b = stack.enter_context(connect(srv.url)), stack.enter_context(connect(srv.url))
        _wait_until(lambda: srv.server.pending == 2)
        third = stack.enter_context(connect(srv.url))
        assert _closed_code(third) == 1013 and srv.server.pending_refused == 1
        t0 = time.monotonic()
        assert _closed_code(a) == 1008 and _closed_code(b) == 1008  # no hello within the timeout
        assert time.monotonic() - t0 < 10
        _wait_until(lambda: srv.server.pending == 0)
        # a robot that says hello gets the full message limit
        with PolicyClient(srv.url, instruction="open the drawer") as robot:
            rng = np.random.default_rng(0)
            frames = {"rgb_static": rng.integers(0, 255, (2, 200, 200, 3), dtype=np.uint8),
                      "rgb_gripper": rng.integers(0, 255, (2, 24, 24, 3), dtype=np.uint8)}
            chunk = robot.infer(frames, timestamps=[0.0, 0.1])  # ~240 kB, far above hello_max_bytes
            assert chunk.actions.shape[1] == 7
            assert srv.server.pending == 0 and len(srv.server.sessions) == 1
