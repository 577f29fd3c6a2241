"""End to end: ``robobert serve`` in a real subprocess serves the example loop driving the play table."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from robobert.client import PolicyClient, ServerError
from test_serve_server import make_checkpoint

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "drive_playtable.py"


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    ckpt = make_checkpoint(tmp_path_factory.mktemp("serve_pt") / "ckpt")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "robobert.cli", "serve", str(ckpt), "--port", "0",
                             "--token", "table-token", "--control-period", "0.05"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    try:
        url, deadline, lines = None, time.monotonic() + 120, []
        while url is None and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            m = re.search(r"on (ws://127\.0\.0\.1:\d+)", line)
            url = m.group(1) if m else None
        assert url, "server did not start:\n" + "".join(lines)
        yield url, proc
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()


def run_example(url: str, *args: str) -> dict:
    r = subprocess.run([sys.executable, str(EXAMPLE), "--url", url, "--token", "table-token", *args],
                       capture_output=True, text=True, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert r.returncode == 0, r.stdout + r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_example_drives_the_play_table_through_the_server(server):
    url, proc = server
    out = run_example(url, "--steps", "10", "--instruction", "open the drawer", "--task", "open_drawer")
    assert out["steps"] == 10 and out["success"] is False  # random weights: nothing is solved
    assert out["executed"] == 10 and out["chunks"] == 3  # Ta = 4: chunks planned at ticks 0, 4, 8
    assert out["dropped"] == 0  # simulated time: every planned action is executed
    out = run_example(url, "--steps", "6", "--mode", "act")
    assert out["steps"] == 6
    # wall-clock pacing with asynchronous inference: every tick gets an action, chunks arrive ahead
    out = run_example(url, "--steps", "12", "--realtime", "--control-period", "0.2")
    assert out["realtime"] and out["executed"] == 12 and out["chunks"] >= 3
    assert proc.poll() is None


def test_subprocess_server_survives_hostile_clients(server):
    url, proc = server
    with pytest.raises(ServerError):
        PolicyClient(url, token="wrong").connect()
    with PolicyClient(url, token="table-token", instruction="turn on the led") as c:
        with pytest.raises(ServerError, match="bad_message"):
            c.send_raw(os.urandom(4096))
        with pytest.raises(ServerError, match="uint8"):
            c.infer({"rgb_static": np.zeros((200, 200, 3), np.float64), "rgb_gripper": np.zeros((84, 84, 3), np.uint8)})
        chunk = c.infer({"rgb_static": np.zeros((200, 200, 3), np.uint8), "rgb_gripper": np.zeros((84, 84, 3), np.uint8)},
                        timestamps=1.0)
        np.testing.assert_allclose(chunk.timestamps, 1.0 + 0.05 * np.arange(4))
    assert proc.poll() is None


def pickled_checkpoint(folder: Path) -> Path:
    (folder / "pickled").mkdir()
    (folder / "pickled" / "model.pt").write_bytes(b"\x80\x04K\x01.")  # a pickle of the number 1
    return folder / "pickled"


@pytest.mark.parametrize("make, message", [(lambda p: p / "missing", "not found"), (pickled_checkpoint, "pickle")])
def test_serve_refuses_bad_checkpoints_with_a_clear_error(tmp_path, make, message):
    r = subprocess.run([sys.executable, "-m", "robobert.cli", "serve", str(make(tmp_path)), "--port", "0"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and message in r.stderr
