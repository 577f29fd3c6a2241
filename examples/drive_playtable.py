"""Drive the built-in play table through a policy server, the way a real robot's control loop would.

Start a server first (``robobert serve CHECKPOINT --port 8765``), then::

    python examples/drive_playtable.py --url ws://127.0.0.1:8765 --instruction "open the drawer" --steps 120

The loop only talks to the server through ``robobert.client`` (numpy + msgpack + websockets): every
control tick it captures the cameras, hands the frame to a ``ChunkedController`` and executes the
action that controller returns. ``--realtime`` paces the loop at the server's control period on the
wall clock, as a robot would, with the next chunk requested in the background while the current one
runs out (asynchronous inference; actions whose time has passed are dropped). Without it the loop
runs on simulated time and executes every planned action (synchronous, reproducible).
``--task`` names the play-table task whose oracle reports success. A JSON summary is printed last.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--url", default="ws://127.0.0.1:8765")
    ap.add_argument("--token", default=None)
    ap.add_argument("--ca-file", default=None, help="PEM file that signs the server's certificate (wss://)")
    ap.add_argument("--instruction", default="open the drawer")
    ap.add_argument("--task", default=None, help="play-table task checked by the oracle, e.g. open_drawer")
    ap.add_argument("--steps", type=int, default=120, help="control ticks to run (stops early on success)")
    ap.add_argument("--scene", default="A")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--realtime", action="store_true", help="pace at the control period, asynchronous inference")
    ap.add_argument("--control-period", type=float, default=None,
                    help="seconds per control tick (default: the server's); slow machines: raise it for --realtime")
    ap.add_argument("--mode", choices=["chunked", "act"], default="chunked",
                    help="chunked: timestamped chunks run by the client; act: one action per request")
    args = ap.parse_args(argv)

    from robobert.client import ChunkedController, PolicyClient
    from robobert.sim import PlayTableEnv
    from robobert.sim.oracle import TaskOracle

    env = PlayTableEnv(scene=args.scene, seed=args.seed)
    obs = env.reset()
    oracle = TaskOracle([args.task]) if args.task else None
    start_info = env.get_info()
    success, steps = False, 0
    late = 0
    with PolicyClient(args.url, token=args.token, instruction=args.instruction,
                      control_period=args.control_period, ca_file=args.ca_file) as client:
        cams = client.spec["cameras"]
        period = client.control_period
        proprio_index = list(client.spec.get("proprio_indices") or range(int(client.spec.get("proprio_dim") or 0)))

        def frame(o: dict) -> tuple[dict, object]:
            images = {c: o["rgb_obs"][c] for c in cams}
            return images, (o["robot_obs"][proprio_index] if proprio_index else None)

        if args.mode == "act":
            controller = None
        elif args.realtime:
            controller = ChunkedController(client, clock=time.monotonic, asynchronous=True)
        else:
            sim_time = {"t": 0.0}
            controller = ChunkedController(client, clock=lambda: sim_time["t"], asynchronous=False)
        t0 = time.monotonic()
        for steps in range(1, args.steps + 1):
            tick = t0 + (steps - 1) * period
            if args.realtime:
                if time.monotonic() > tick + 0.5 * period:
                    late += 1  # the loop (rendering + physics) could not keep the control rate
                while time.monotonic() < tick:
                    time.sleep(min(0.002, max(tick - time.monotonic(), 0.0)))
            images, proprio = frame(obs)
            if controller is None:
                action = client.act(images, proprio, timestamp=(steps - 1) * period)
            else:
                t = time.monotonic() if args.realtime else (steps - 1) * period
                if not args.realtime:
                    sim_time["t"] = t
                controller.observe(images, proprio, t=t)
                action = controller.action(t)
            obs, _, _, _ = env.step(action)
            if oracle is not None and oracle.completed(start_info, env.get_info()):
                success = True
                break
        wall = time.monotonic() - t0
        if controller is not None:
            controller.close()
        stats = dict(controller.stats) if controller is not None else {}
        rtts = []
        for _ in range(5):
            rtts.append(client.ping())
    env.close()
    summary = {"steps": steps, "success": success if oracle else None, "wall_s": round(wall, 3),
               "steps_per_s": round(steps / wall, 2), "mode": args.mode, "realtime": args.realtime,
               "control_period": period, "late_ticks": late,
               "ping_ms": round(1000 * statistics.median(rtts), 2), **stats}
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
