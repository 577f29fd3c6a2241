"""Stalled TLS connections to the policy server under CPU load: as shipped against TLS 1.3 session tickets.

    python benchmarks/serve_tls_connect.py                      # 1500 connections per variant, 2 busy cores
    python benchmarks/serve_tls_connect.py --connections 500 --load 0 --repeats 3

A :class:`BackgroundServer` with a self-signed certificate (made with ``openssl``) serves a micro
policy with random weights on 127.0.0.1. One client after another connects with
:class:`PolicyClient` (TLS handshake, websocket upgrade, hello), pings and closes. ``--load`` busy
processes share the cores meanwhile, as a training or a test suite does. A connection that takes
over a second counts as stalled (a healthy one takes a few milliseconds; a stalled one waits for the
server's 10 s opening timeout). Two variants alternate, ``--repeats`` times each: ``shipped`` (the
server sends no session tickets) and ``tickets`` (the SSL context's default of two TLS 1.3 tickets,
how the server ran before). Printed per variant: connections, stalled, median connect time, wall
time without the stalls.
"""

from __future__ import annotations

import argparse
import multiprocessing
import ssl
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import machine_line  # noqa: E402


class _TicketsContext(ssl.SSLContext):
    """An SSL context that keeps OpenSSL's default session tickets whatever the server sets."""

    @property
    def num_tickets(self) -> int:  # type: ignore[override]
        return super().num_tickets

    @num_tickets.setter
    def num_tickets(self, value: int) -> None:
        pass


def _busy() -> None:
    while True:
        pass


def run_variant(policy, cert: Path, key: Path, n: int, tickets: bool) -> dict:
    from robobert.client import PolicyClient
    from robobert.serve.config import ServeConfig
    from robobert.serve.server import BackgroundServer

    cfg = ServeConfig(port=0, token="t", tls_cert=str(cert), tls_key=str(key))
    srv = BackgroundServer(policy, cfg)
    original = ssl.SSLContext
    if tickets:  # only while the server builds its context: ssl's own helpers name ssl.SSLContext
        ssl.SSLContext = _TicketsContext
    try:
        srv.start()
    finally:
        ssl.SSLContext = original
    times, stalled, errors = [], 0, 0
    try:
        for _ in range(n):
            t = time.perf_counter()
            try:
                with PolicyClient(srv.url, token="t", ca_file=str(cert), timeout=30) as c:
                    c.ping()
            except Exception:  # a stall ends with the server dropping the connection
                errors += 1
            dt = time.perf_counter() - t
            stalled += dt > 1.0
            times.append(dt)
    finally:
        srv.stop()
    if errors > stalled:
        raise RuntimeError(f"{errors} of {n} connections failed, {stalled} of them after a stall")
    healthy = [t for t in times if t <= 1.0]
    return {"n": n, "stalled": stalled, "errors": errors, "median_ms": 1000 * statistics.median(times),
            "healthy_s": sum(healthy)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--connections", type=int, default=1500)
    ap.add_argument("--load", type=int, default=2, help="busy processes beside the client and server")
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args()
    if not 1 <= args.connections <= 20000 or not 0 <= args.load <= 16 or not 1 <= args.repeats <= 10:
        raise SystemExit("--connections 1..20000, --load 0..16, --repeats 1..10")

    import torch

    from robobert.policy import RoboBERTPolicy
    from robobert.policy.testing import make_tiny_bert, micro_config
    from robobert.serve.testing import self_signed_certificate

    torch.set_num_threads(1)
    print(machine_line())
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        cert, key = self_signed_certificate(tmp)
        torch.manual_seed(0)
        policy = RoboBERTPolicy(micro_config(text_encoder_path=make_tiny_bert(tmp / "bert")))
        load = [multiprocessing.Process(target=_busy, daemon=True) for _ in range(args.load)]
        for p in load:
            p.start()
        results: dict[str, list[dict]] = {"shipped": [], "tickets": []}
        try:
            for r in range(args.repeats):
                for name in results:
                    res = run_variant(policy, cert, key, args.connections, tickets=name == "tickets")
                    results[name].append(res)
                    print(f"  repeat {r + 1} {name:8s} {res['stalled']:3d} stalled of {res['n']}, "
                          f"median {res['median_ms']:.1f} ms, healthy {res['healthy_s']:.1f} s", flush=True)
        finally:
            for p in load:
                p.terminate()
    print(f"{args.connections} connections x {args.repeats} per variant, {args.load} busy processes beside")
    for name, rs in results.items():
        stalled = sum(r["stalled"] for r in rs)
        print(f"{name:8s} stalled {stalled} of {sum(r['n'] for r in rs)}; median connect "
              f"{statistics.median(r['median_ms'] for r in rs):.1f} ms; "
              f"healthy wall {statistics.median(r['healthy_s'] for r in rs):.1f} s")


if __name__ == "__main__":
    main()
