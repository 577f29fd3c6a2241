"""Play-table benchmark: env steps per second (with both cameras / physics only), recording throughput,
and the scripted experts' success rate per task over N seeds per scene.

    python benchmarks/sim_speed.py                      # 20 seeds per task and scene, 2 worker processes
    python benchmarks/sim_speed.py --seeds 5 --scenes A --workers 1
    python benchmarks/sim_speed.py --scenes A --no-success  # the speeds only (own look and random looks)

Prints the machine, then the figures (medians of several timed runs) and a success table.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import machine_line  # noqa: E402


def _steps_per_second(scene: str, render: bool, steps: int, runs: int) -> float:
    from robobert.sim import PlayTableEnv

    rates = []
    with PlayTableEnv(scene, seed=0, render=render) as env:
        env.reset()
        for r in range(runs):
            t0 = time.perf_counter()
            for i in range(steps):
                sign = 1.0 if (i // 10) % 2 else -1.0
                env.step(np.array([0.5 * sign, 0.3 * sign, 0.2 * sign, 0, 0, 0.3 * sign, 1.0 if r % 2 else -1.0]))
            rates.append(steps / (time.perf_counter() - t0))
    return statistics.median(rates)


def _recording_rate(scene: str, tasks: list[str], random_looks: float = 0.0) -> tuple[float, int]:
    """Frames/s of the recorder (expert + both cameras + frame bookkeeping, no disk) over a few demos;
    ``random_looks`` 1: every demo painted in a random look (``robobert collect --random-looks``)."""
    from robobert.sim import PlayTableEnv
    from robobert.sim.recorder import CollectConfig, Unit, record_unit

    cfg = CollectConfig(out="unused", scenes=[scene], tasks=tasks, episodes_per_task=1, random_looks=random_looks)
    frames, elapsed = 0, 0.0
    with PlayTableEnv(scene, seed=0) as env:
        if random_looks:  # a worker loads its random textures once, at its first painted demo: not timed here
            from robobert.sim.looks import paint

            paint(env, np.random.default_rng(0))
            paint(env, None)
        for i, task in enumerate(tasks):
            t0 = time.perf_counter()
            result = record_unit(env, Unit(scene, task, i), cfg)
            elapsed += time.perf_counter() - t0
            frames += 0 if result is None else len(result["arrays"]["rel_actions"])
    return frames / elapsed, frames


def _success_job(args: tuple[str, str, int, float]) -> tuple[str, str, int, int, int]:
    scene, task, seeds, noise = args
    from robobert.sim import PlayTableEnv
    from robobert.sim.experts import ScriptedExpert
    from robobert.sim.recorder import run_demo

    ok, steps = 0, 0
    with PlayTableEnv(scene, seed=0, render=False) as env:
        for seed in range(seeds):
            rng = np.random.default_rng([seed, ord(scene), len(task), sum(map(ord, task))])
            expert = ScriptedExpert(env, noise=noise, seed=seed)
            success, anns = run_demo(env, expert, task, rng)
            ok += success
            if success:
                steps += anns[-1][1] - anns[-1][0] + 1
    return scene, task, ok, seeds, steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", default="A,B,C,D")
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--noise", type=float, default=0.05, help="expert action noise (collect's default)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--no-success", action="store_true", help="only the speed figures, not the success table")
    args = parser.parse_args()
    from robobert.sim.tasks import TASKS

    scenes = [s.strip() for s in args.scenes.split(",")]
    print(f"machine: {machine_line()}")
    import pybullet

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"PyBullet API {pybullet.getAPIVersion()}, TinyRenderer (CPU), DIRECT mode; "
          f"1-min load average at start {load:.1f} (timings scale with other load on the machine)")
    print()
    print(f"env.step, median of {args.runs} runs x {args.steps} steps (30 Hz control, 8 physics steps each):")
    for scene in scenes[:1] + scenes[-1:] if len(scenes) > 1 else scenes:
        cams = _steps_per_second(scene, True, args.steps, args.runs)
        phys = _steps_per_second(scene, False, args.steps * 4, args.runs)
        print(f"  scene {scene}: {cams:7.1f} steps/s with rgb_static 200x200 + rgb_gripper 84x84 "
              f"({1000 / cams:5.1f} ms/step); {phys:7.1f} steps/s without cameras ({1000 / phys:4.1f} ms/step)")
    demo_tasks = ["open_drawer", "lift_red_block_table", "turn_on_led"]
    own, painted = [], []
    for _ in range(max(1, args.runs // 2)):  # interleaved, so that other load falls on both alike
        own.append(_recording_rate(scenes[0], demo_tasks))
        painted.append(_recording_rate(scenes[0], demo_tasks, random_looks=1.0))
    rate, frames = statistics.median(r for r, _ in own), own[0][1]
    rate_p = statistics.median(r for r, _ in painted)
    print(f"  recorder (expert + cameras, in memory), scene {scenes[0]}: {rate:.1f} frames/s over {frames} frames; "
          f"every demo in a random look (--random-looks 1): {rate_p:.1f} frames/s ({rate_p / rate:.2f} x); "
          f"median of {len(own)} runs each")
    if args.no_success:
        return
    print()
    jobs = [(s, t, args.seeds, args.noise) for s in scenes for t in TASKS]
    t0 = time.perf_counter()
    if args.workers > 1:
        with mp.get_context("spawn").Pool(args.workers) as pool:
            results = pool.map(_success_job, jobs, chunksize=1)
    else:
        results = [_success_job(j) for j in jobs]
    wall = time.perf_counter() - t0
    table = {(s, t): (ok, n, steps) for s, t, ok, n, steps in results}
    print(f"expert success rate over {args.seeds} seeds per task and scene (noise {args.noise}; "
          f"random symbolic states; {wall:.0f} s on {args.workers} processes):")
    header = f"  {'task':28s}" + "".join(f"{s:>7s}" for s in scenes) + "   steps"
    print(header)
    worst = 1.0
    for task in TASKS:
        cells, steps, done = [], 0, 0
        for s in scenes:
            ok, n, st = table[(s, task)]
            worst = min(worst, ok / n)
            cells.append(f"{100 * ok / n:6.0f}%")
            steps, done = steps + st, done + ok
        print(f"  {task:28s}" + "".join(cells) + f"   {steps / max(done, 1):5.0f}")
    total_ok = sum(v[0] for v in table.values())
    total = sum(v[1] for v in table.values())
    print(f"  overall {100 * total_ok / total:.1f}% of {total} demos; worst task/scene {100 * worst:.0f}%"
          f" (goal: >= 95% each)")


if __name__ == "__main__":
    main()
