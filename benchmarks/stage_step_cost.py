"""What a training step of the quickstart's policy costs in each stage, and with a narrower action head:
the ratios the quickstart's plan needs to turn a budget into steps.

The policy is the quickstart's (``tiny`` with one observation frame, the grounding readout and, unless
``--scratch``, the shipped ``playtable`` weights). In stage 1 a grounding-pretrained CNN keeps its leading
blocks frozen, as the paper's stage 1 keeps its CLIP frozen but for the last block; stage 2 trains all of it.
Each variant is timed in rounds that alternate between the variants in one process (so a busy machine slows
them alike), each round the median of ``--repeats`` steps after untimed warm-up steps
(:func:`robobert.train.speed.step_times`). Prints each variant's median step and its ratio to the first.

    python benchmarks/stage_step_cost.py
    python benchmarks/stage_step_cost.py --down-dims 64,128,256 32,64,128 --rounds 5 --threads 2
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from _machine import machine_line  # noqa: E402

from robobert.config import int_list  # noqa: E402


def build(stage: str, down_dims: tuple[int, ...], scratch: bool):
    """The quickstart's policy with ``down_dims`` UNet widths, frozen as ``stage`` freezes it."""
    from robobert.policy import RoboBERTPolicy
    from robobert.quickstart import QuickstartConfig, policy_config
    from robobert.train.config import STAGE_FREEZING

    quickstart = QuickstartConfig(unet_widths=list(down_dims))
    cfg = policy_config(quickstart.replace(pretrained_grounding="none") if scratch else quickstart)
    policy = RoboBERTPolicy(cfg)
    policy.freeze(STAGE_FREEZING[stage])
    policy.set_action_stats({"min": -np.ones(cfg.action_dim), "max": np.ones(cfg.action_dim)})
    return policy


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--down-dims", type=int_list, nargs="+", default=[(64, 128, 256), (32, 64, 128)],
                   metavar="C1,C2,C3", help="UNet widths to compare (tiny: 64,128,256)")
    p.add_argument("--stages", nargs="+", default=["stage1", "stage2"], choices=["stage1", "stage2"])
    p.add_argument("--scratch", action="store_true", help="a CNN learnt from scratch (nothing frozen in stage 1)")
    p.add_argument("--rounds", type=int, default=4)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: as the trainer chooses)")
    args = p.parse_args(argv)
    from robobert.train.speed import step_reading, step_times

    print(f"machine: {machine_line()}", flush=True)
    variants = {f"{stage}, UNet {','.join(map(str, d))}": build(stage, d, args.scratch)
                for d in args.down_dims for stage in args.stages}
    readings: dict[str, list[float]] = {k: [] for k in variants}
    for r in range(args.rounds):
        for name, policy in variants.items():
            times = step_times(args.warmup + args.repeats, batch_size=args.batch_size, threads=args.threads,
                               policy=policy)
            readings[name].append(step_reading(times, args.warmup, args.repeats))
        print(f"round {r + 1}/{args.rounds}: " + ", ".join(f"{v[-1] * 1000:.0f}" for v in readings.values()) + " ms",
              flush=True)
    first = statistics.median(next(iter(readings.values())))
    cnn = "learnt from scratch" if args.scratch else "from the shipped grounding weights"
    print(f"\nthe quickstart's policy (CNN {cnn}), batch {args.batch_size}, 96/84 px, torch threads "
          f"{args.threads or 'as the trainer chooses'}; median over {args.rounds} alternating rounds of the median of {args.repeats} steps:")
    print("| variant | step ms | over the first |\n|---|---:|---:|")
    for name, values in readings.items():
        med = statistics.median(values)
        print(f"| {name} | {med * 1000:.0f} | {med / first:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
