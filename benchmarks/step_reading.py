"""How the quickstart's step reading behaves in a fresh process: the time of each of the first optimizer steps,
and what a reading of ``warmup`` untimed steps and the median of ``repeats`` gives against the steady step.

The quickstart sizes its training from one reading of :func:`robobert.train.speed.measure_step_seconds`
taken in the process that then trains, so the reading must not depend on when in a process's life it is
taken. Every round starts a fresh process that runs ``--steps`` steps of the ``tiny`` preset (the step that
``measure_speed`` times) and records each step's wall time; readings for several warm-up and repeat counts
are computed from the same step sequence, so they are compared on the same process, and the steady step is
the median of the last third of the steps.

    python benchmarks/step_reading.py                  # 8 fresh processes, 14 steps each
    python benchmarks/step_reading.py --rounds 16 --threads 2
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _machine import machine_line  # noqa: E402
from robobert.train.speed import step_reading  # noqa: E402

READINGS = ((1, 3), (3, 5))  # (warmup, repeats): before and after 2026-12-24


def _child(steps: int, threads: int | None) -> None:
    """One fresh process: the per-step wall times of ``steps`` optimizer steps, as JSON on stdout."""
    from robobert.train.speed import step_times

    print(json.dumps(step_times(steps, threads=threads)))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rounds", type=int, default=8, help="fresh processes")
    p.add_argument("--steps", type=int, default=14, help="optimizer steps per process")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: as the trainer chooses)")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        _child(args.steps, args.threads)
        return
    need = max(w + r for w, r in READINGS)
    if args.steps < need + 3:
        p.error(f"--steps must be at least {need + 3} (the longest reading and a steady tail)")
    print(f"machine: {machine_line()}")
    cmd = [sys.executable, __file__, "--child", "--steps", str(args.steps)]
    if args.threads:
        cmd += ["--threads", str(args.threads)]
    runs = []
    for i in range(args.rounds):
        out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
        runs.append(json.loads(out.strip().splitlines()[-1]))
        print(f"  process {i + 1}/{args.rounds}: " + " ".join(f"{t:.3f}" for t in runs[-1]), flush=True)
    tail = args.steps - args.steps // 3
    steady = [statistics.median(t[tail:]) for t in runs]
    print(f"\ntiny preset, batch 32, cameras 96/84 px, {args.rounds} fresh processes of {args.steps} steps "
          f"(steady: the median of steps {tail + 1}-{args.steps}):")
    print("| step | median s | over steady |")
    print("|---:|---:|---:|")
    for k in range(args.steps):
        ratios = [t[k] / s for t, s in zip(runs, steady)]
        print(f"| {k + 1} | {statistics.median(t[k] for t in runs):.3f} | {statistics.median(ratios):.2f} |")
    print("\n| reading | median s | over steady, median | over steady, max | spread (max / min) |")
    print("|---|---:|---:|---:|---:|")
    for warmup, repeats in READINGS:
        values = [step_reading(t, warmup, repeats) for t in runs]
        ratios = [v / s for v, s in zip(values, steady)]
        print(f"| warmup {warmup}, median of {repeats} | {statistics.median(values):.3f} | "
              f"{statistics.median(ratios):.2f} | {max(ratios):.2f} | {max(values) / min(values):.2f} |")
    print(f"| steady | {statistics.median(steady):.3f} | 1.00 | 1.00 | {max(steady) / min(steady):.2f} |")
    (old_w, old_r), (new_w, new_r) = READINGS
    pairs = [step_reading(t, new_w, new_r) / step_reading(t, old_w, old_r) for t in runs]
    print(f"\nnew reading over old, same process: median {statistics.median(pairs):.3f} "
          f"(min {min(pairs):.3f}, max {max(pairs):.3f})")


if __name__ == "__main__":
    main()
