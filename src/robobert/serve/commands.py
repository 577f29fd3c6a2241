"""``robobert serve CHECKPOINT``: the policy server verb (and the robot options of ``convert``)."""

from __future__ import annotations

import argparse
import sys

from robobert.config import ConfigError
from robobert.data.robot_sources.base import RobotSourceOptions


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "serve", help="serve a trained policy to robots over a websocket (msgpack + numpy)",
        description="Load CHECKPOINT once and serve action chunks to robots: one session per connection "
                    "(observation history, action queue, instruction). Binds to 127.0.0.1 unless --host says "
                    "otherwise. Clients: robobert.client.PolicyClient / ChunkedController.")
    p.add_argument("checkpoint", help="policy folder written by training (config.json + model.safetensors)")
    p.add_argument("--host", default="127.0.0.1", help="interface to bind (default 127.0.0.1: this machine only)")
    p.add_argument("--port", type=int, default=8765, help="TCP port (0: any free port, printed at start)")
    p.add_argument("--token", default=None, help="shared secret robots must send in their hello (default: none)")
    p.add_argument("--tls-cert", default=None, help="PEM certificate chain: serve wss:// (with --tls-key)")
    p.add_argument("--tls-key", default=None, help="PEM private key of --tls-cert")
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda, cuda:1, ...)")
    p.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads (default: torch's choice; 1 is steadier on a busy CPU)")
    p.add_argument("--control-period", type=float, default=1 / 30, help="seconds between two robot actions")
    p.add_argument("--chunk", choices=["n_action_steps", "horizon"], default="n_action_steps",
                   help="actions per reply: the policy's Ta (default) or all T-To+1 planned ones")
    p.add_argument("--max-batch", type=int, default=8, help="robots' requests run together in one forward pass")
    p.add_argument("--max-sessions", type=int, default=64, help="robots connected at once")
    p.add_argument("--max-message-mb", type=float, default=16.0, help="largest accepted request (MiB)")
    p.add_argument("--max-pending", type=int, default=16,
                   help="connections that have not said hello yet, at once (each may send at most 64 KiB "
                        "frames and must say hello within --hello-timeout seconds)")
    p.add_argument("--hello-timeout", type=float, default=10.0, help="seconds a new connection has to say hello")
    p.add_argument("--seed", type=int, default=0, help="seed of the sampler's noise")
    p.add_argument("--backend", choices=("auto", "torch", "onnxruntime"), default="auto",
                   help="inference backend (default auto: onnxruntime when installed, unless the CPU runs the "
                        "config's bf16 natively); graphs kept in CHECKPOINT/onnx")
    p.add_argument("--raw-gripper", action="store_true", help="do not binarise the gripper action to +-1")
    p.add_argument("--image-size", action="append", default=[], metavar="CAM=HxW",
                   help="image size a camera's frames come at, where it differs from the policy's demonstrations "
                        "(default: their sizes, from CHECKPOINT/demonstrations.json; a differing size is served "
                        "with a warning); repeatable")
    p.set_defaults(func=_serve)

    # the robot-dataset options of the data area's `convert` verb live with the robot sources
    try:
        from robobert.data.robot_sources import extend_convert_verb
    except ImportError:
        return
    extend_convert_verb(subparsers)


def _prepare_onnx(policy, folder) -> None:
    """Export (or load) the onnxruntime graphs before the first robot connects, and check them against torch;
    cameras at native resolution get their graphs at their first request."""
    from robobert.policy.onnx_backend import export_onnx

    if any(policy.config.vision.size_for(c) is None for c in policy.config.cameras):
        return
    report = export_onnx(policy, folder, keep=True)
    print(f"onnxruntime graphs ready in {folder} ({', '.join(report['graphs'])}); max |chunk - torch| "
          f"{report['max_abs_diff']:.1e}", flush=True)


def _serve(args: argparse.Namespace) -> int:
    import asyncio
    import logging
    import os
    from pathlib import Path

    from robobert.serve.config import ServeConfig  # with the server (asyncio, websockets): not needed for --help
    from robobert.serve.server import serve_forever

    token = args.token if args.token is not None else os.environ.get("ROBOBERT_SERVE_TOKEN")
    if token is not None and not token.strip():
        where = "--token" if args.token is not None else "ROBOBERT_SERVE_TOKEN"
        print(f"error: {where} is empty (an unset variable in --token \"$SECRET\"?): give a non-empty secret, "
              "or leave the option out to serve without authentication", file=sys.stderr)
        return 2
    try:
        image_sizes = RobotSourceOptions.parse_size_args(args.image_size)  # the CAM=HxW form convert takes
        cfg = ServeConfig(host=args.host, port=args.port, token=token, device=args.device, threads=args.threads,
                          tls_cert=args.tls_cert, tls_key=args.tls_key,
                          control_period=args.control_period, chunk_actions=args.chunk, max_batch=args.max_batch,
                          max_sessions=args.max_sessions, max_pending=args.max_pending,
                          hello_timeout_s=args.hello_timeout, max_message_bytes=int(args.max_message_mb * 1024 * 1024),
                          seed=args.seed, binarize_gripper=not args.raw_gripper, image_sizes=image_sizes)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    from robobert.policy import RoboBERTPolicy

    try:
        policy = RoboBERTPolicy.from_pretrained(args.checkpoint, device=args.device)
    except (FileNotFoundError, ValueError) as e:
        print(f"error: cannot load {args.checkpoint}: {e}", file=sys.stderr)
        return 2
    from robobert.serve.engine import expected_camera_sizes

    try:
        expected_camera_sizes(policy, cfg.image_sizes)
    except ValueError as e:
        print(f"error: --image-size: {e}", file=sys.stderr)
        return 2
    if args.threads is not None:  # before the onnxruntime sessions are made: they take torch's thread count
        import torch

        torch.set_num_threads(args.threads)
    try:
        if policy.use_backend(args.backend, onnx_dir=Path(args.checkpoint) / "onnx") == "onnxruntime":
            _prepare_onnx(policy, Path(args.checkpoint) / "onnx")
    except ImportError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")

    def ready(server) -> None:
        for note in server.engine.camera_sizes.notes:
            print(f"note: {note}", flush=True)
        for warning in server.engine.camera_sizes.warnings:
            print(f"warning: {warning}", file=sys.stderr, flush=True)
        print(f"serving {args.checkpoint} on {server.url} "
              f"(cameras {', '.join(server.config.cameras)}; token {'required' if cfg.token else 'off'}; "
              f"inference backend {policy.backend_description()})", flush=True)

    try:
        asyncio.run(serve_forever(policy, cfg, ready=ready))
    except OSError as e:
        print(f"error: cannot listen on {cfg.host}:{cfg.port}: {e}", file=sys.stderr)
        return 2
    return 0
