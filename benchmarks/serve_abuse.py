"""Peak memory of the policy server against N unauthenticated connections sending oversized frames.

    python benchmarks/serve_abuse.py                        # N = 1, 10, 30, 100 against this checkout
    python benchmarks/serve_abuse.py --n 1,10 --src OTHER/src --label old   # another revision's server

A ``robobert serve`` subprocess (a micro policy with random weights, bound to 127.0.0.1 only) is
sampled for its resident memory (``/proc/PID/status`` VmRSS, every 10 ms). For each N, N threads
each open a websocket (a real handshake), never say hello, and stream one frame that declares 64 MiB
and sends zeros as fast as the server reads them, reconnecting when closed, for ``--seconds``
seconds. Reported per N: idle RSS before, peak RSS during, peak minus idle, and how the
connections ended (closed by the server, refused, still open). Bounded: N <= 200, at most
``--seconds`` (<= 30) per N, loopback only. The goal is a peak flat in N (at most 100 MB above
idle at 100 connections). Linux only (reads /proc).
"""

from __future__ import annotations

import argparse
import base64
import os
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import machine_line  # noqa: E402

HOST = "127.0.0.1"
DECLARED = 64 * 1024 * 1024
PIECE = 64 * 1024


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


class Sampler(threading.Thread):
    """The peak VmRSS of ``pid`` since the last :meth:`reset`."""

    def __init__(self, pid: int) -> None:
        super().__init__(daemon=True)
        self.pid, self.peak, self._stop = pid, 0.0, threading.Event()

    def reset(self) -> float:
        self.peak = rss_mb(self.pid)
        return self.peak

    def run(self) -> None:
        while not self._stop.wait(0.01):
            try:
                self.peak = max(self.peak, rss_mb(self.pid))
            except (OSError, ValueError):
                return

    def stop(self) -> None:
        self._stop.set()


def make_checkpoint(folder: Path) -> Path:
    import numpy as np
    import torch

    from robobert.policy import RoboBERTPolicy
    from robobert.policy.testing import make_tiny_bert, micro_config

    torch.manual_seed(0)
    policy = RoboBERTPolicy(micro_config(text_encoder_path=make_tiny_bert(folder / "bert")))
    policy.set_action_stats({"min": -np.ones(7), "max": np.ones(7), "mean": np.zeros(7), "std": np.ones(7)})
    policy.save_pretrained(folder / "ckpt")
    return folder / "ckpt"


def handshake(port: int) -> socket.socket:
    s = socket.create_connection((HOST, port), timeout=10)
    key = base64.b64encode(os.urandom(16)).decode()
    s.sendall((f"GET / HTTP/1.1\r\nHost: {HOST}:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
               f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n").encode())
    reply = b""
    while b"\r\n\r\n" not in reply:
        chunk = s.recv(4096)
        if not chunk:
            raise ConnectionError("closed during the handshake")
        reply += chunk
    if b" 101 " not in reply.split(b"\r\n", 1)[0]:
        raise ConnectionError(reply.split(b"\r\n", 1)[0].decode(errors="replace"))
    return s


def abuse(port: int, until: float, counts: dict[str, int], lock: threading.Lock) -> None:
    """Until ``until``: connect, declare a 64 MiB binary frame and stream its payload; reconnect when closed."""
    header = bytes([0x82, 0x80 | 127]) + struct.pack("!Q", DECLARED) + os.urandom(4)
    piece = b"\x00" * PIECE
    while time.monotonic() < until:
        try:
            s = handshake(port)
        except (OSError, ConnectionError):
            with lock:
                counts["refused"] += 1
            time.sleep(0.05)
            continue
        outcome = "still sending at the end"
        try:
            s.settimeout(1.0)
            s.sendall(header)
            sent = 0
            while time.monotonic() < until and sent < DECLARED:
                s.sendall(piece)
                sent += PIECE
            if sent >= DECLARED:
                outcome = "whole frame sent"
        except socket.timeout:
            outcome = "stalled (server not reading)"
        except OSError:
            outcome = "reset by the server"
        try:
            s.settimeout(1.0)
            reply = s.recv(64)
            if len(reply) >= 4 and reply[0] == 0x88:
                outcome = f"closed by the server ({struct.unpack('!H', reply[2:4])[0]})"
        except OSError:
            pass
        finally:
            s.close()
        with lock:
            counts[outcome] = counts.get(outcome, 0) + 1


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", default="1,10,30,100", help="comma-separated connection counts (each <= 200)")
    ap.add_argument("--seconds", type=float, default=4.0, help="abuse time per N (<= 30)")
    ap.add_argument("--src", default=None, help="PYTHONPATH of the server (another revision's src/)")
    ap.add_argument("--label", default="this checkout")
    args = ap.parse_args()
    counts_n = [int(v) for v in args.n.split(",")]
    if any(not 1 <= n <= 200 for n in counts_n) or not 0 < args.seconds <= 30:
        raise SystemExit("--n values must lie in 1..200 and --seconds in (0, 30]")
    print(machine_line())
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = make_checkpoint(Path(tmp))
        env = dict(os.environ, OMP_NUM_THREADS="1")
        if args.src:
            env["PYTHONPATH"] = args.src
        proc = subprocess.Popen([sys.executable, "-m", "robobert.cli", "serve", str(ckpt), "--host", HOST,
                                 "--port", "0", "--threads", "1"], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                                text=True, env=env)
        try:
            line = proc.stdout.readline()
            if " on ws://" not in line:
                raise SystemExit(f"the server did not start: {line!r}")
            port = int(line.split(" on ws://", 1)[1].split()[0].rsplit(":", 1)[1])
            sampler = Sampler(proc.pid)
            sampler.start()
            time.sleep(1.0)
            print(f"server: {args.label} (pid {proc.pid}, port {port}); {args.seconds:g} s per N; each connection "
                  f"declares a {DECLARED >> 20} MiB frame and streams it")
            print("| N | idle RSS MB | peak RSS MB | peak - idle MB | connection outcomes |")
            print("|---|---|---|---|---|")
            for n in counts_n:
                time.sleep(1.0)
                idle = sampler.reset()
                counts: dict[str, int] = {"refused": 0}
                lock = threading.Lock()
                until = time.monotonic() + args.seconds
                threads = [threading.Thread(target=abuse, args=(port, until, counts, lock), daemon=True)
                           for _ in range(n)]
                for t in threads:
                    t.start()
                for t in threads:
                    t.join(timeout=args.seconds + 15)
                if proc.poll() is not None:
                    raise SystemExit(f"the server exited (code {proc.returncode}) at N = {n}")
                outcomes = ", ".join(f"{k} {v}" for k, v in sorted(counts.items()) if v)
                print(f"| {n} | {idle:.0f} | {sampler.peak:.0f} | {sampler.peak - idle:.0f} | {outcomes} |", flush=True)
            sampler.stop()
        finally:
            proc.terminate()
            proc.wait(timeout=30)


if __name__ == "__main__":
    main()
