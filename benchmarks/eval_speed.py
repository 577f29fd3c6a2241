"""Long-horizon evaluation throughput: chains per hour on the built-in play table, 1 and 2 workers.

The policy is the ``tiny`` preset with random weights (its speed, not its skill, is measured): it
fails its first subtask, so every chain runs the full step limit (360 steps by default), which is
also what dominates the cost of evaluating a weak policy. Each setting runs ``--repeats`` times
into a fresh output folder; the median is printed with the machine it ran on.

    python benchmarks/eval_speed.py --chains 4 --repeats 3
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path


def build_checkpoint(folder: Path) -> Path:
    import numpy as np
    import torch

    from robobert.policy import RoboBERTPolicy, make_preset

    torch.manual_seed(0)
    policy = RoboBERTPolicy(make_preset("tiny"))
    policy.set_action_stats({"min": -np.ones(7), "max": np.ones(7), "mean": np.zeros(7), "std": np.ones(7)})
    return policy.save_pretrained(folder)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--chains", type=int, default=4, help="chains per run (use a multiple of the worker count)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--max-steps", type=int, default=360)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    args = parser.parse_args()

    import torch

    torch.set_num_threads(1)
    from robobert.evaluate import EvalConfig, evaluate

    print(f"machine: {platform.platform()}, {os.cpu_count()} CPUs, python {platform.python_version()}, "
          f"torch {torch.__version__}")
    print(f"policy: tiny preset, random weights; {args.chains} chains per run, {args.max_steps} steps per subtask")
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = build_checkpoint(Path(tmp) / "tiny")
        for workers in args.workers:
            rates, steps = [], []
            for r in range(args.repeats):
                cfg = EvalConfig(policy="checkpoint", checkpoint=str(ckpt), chains=args.chains, workers=workers,
                                 max_steps=args.max_steps)
                t0 = time.perf_counter()
                evaluate(cfg, Path(tmp) / f"w{workers}-r{r}", progress=False)
                dt = time.perf_counter() - t0
                import json

                doc = json.loads((Path(tmp) / f"w{workers}-r{r}" / "results.json").read_text())
                steps.append(sum(s["steps"] for c in doc["chains"] for s in c["subtasks"]))
                rates.append(args.chains / dt * 3600)
            med = statistics.median(rates)
            print(f"workers={workers}: median {med:.0f} chains/hour "
                  f"(runs: {', '.join(f'{x:.0f}' for x in rates)}; {statistics.median(steps):.0f} env steps per run; "
                  f"includes worker start-up and policy loading)")


if __name__ == "__main__":
    main()
