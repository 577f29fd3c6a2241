"""Long-horizon evaluation throughput on the built-in play table: chains per hour against worker
processes (one ``robobert eval``) and against ranks (``robobert eval --shard I/N`` processes side by
side, merged by the last one), with the scaling efficiency against one rank measured in the same run.

The policy is the ``tiny`` preset with random weights (its speed, not its skill, is measured): it
fails its first subtask, so every chain runs the full step limit (360 steps by default), which is
also what dominates the cost of evaluating a weak policy. The settings are measured in turn, one
after the other in each of ``--repeats`` rounds (so a change in the machine's load hits all of
them), each into a fresh output folder; medians are printed with the machine they ran on. A rank is
a real ``robobert eval`` process (start-up, imports and policy loading included), as on a cluster.
``chain s`` is the median of the chains' own wall time (results.json), the per-chain cost
docs/scale.md extrapolates from.

    python benchmarks/eval_speed.py --chains 4 --repeats 3                 # workers 1, 2 and ranks 1, 2
    python benchmarks/eval_speed.py --chains 8 --ranks 1 2 4 --workers     # ranks only
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import machine_line  # noqa: E402


def build_checkpoint(folder: Path) -> Path:
    import numpy as np
    import torch

    from robobert.policy import RoboBERTPolicy, make_preset

    torch.manual_seed(0)
    policy = RoboBERTPolicy(make_preset("tiny"))
    policy.set_action_stats({"min": -np.ones(7), "max": np.ones(7), "mean": np.zeros(7), "std": np.ones(7)})
    return policy.save_pretrained(folder)


def _eval_args(ckpt: Path, out: Path, chains: int, max_steps: int, workers: int = 1) -> list[str]:
    return [sys.executable, "-m", "robobert.cli", "eval", str(ckpt), "--chains", str(chains), "--max-steps",
            str(max_steps), "--workers", str(workers), "--no-progress", "--out", str(out)]


def run_workers(ckpt: Path, out: Path, chains: int, max_steps: int, workers: int) -> float:
    """Wall seconds of one ``robobert eval`` process with ``workers`` worker processes."""
    t0 = time.perf_counter()
    subprocess.run(_eval_args(ckpt, out, chains, max_steps, workers), check=True, env=_env(),
                   stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def run_ranks(ckpt: Path, out: Path, chains: int, max_steps: int, ranks: int) -> float:
    """Wall seconds from starting ``ranks`` ``--shard I/N`` processes to the merged report."""
    t0 = time.perf_counter()
    procs = [subprocess.Popen(_eval_args(ckpt, out, chains, max_steps) + ["--shard", f"{i}/{ranks}"], env=_env(),
                              stdout=subprocess.DEVNULL) for i in range(ranks)]
    codes = [p.wait() for p in procs]
    dt = time.perf_counter() - t0
    if any(codes) or not (out / "results.json").is_file():
        raise SystemExit(f"a rank failed (exit codes {codes}) or no merged report in {out}")
    return dt


def _env() -> dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": "1", "TOKENIZERS_PARALLELISM": "false"}


def _chain_seconds(out: Path) -> list[float]:
    return [c["seconds"] for c in json.loads((out / "results.json").read_text())["chains"]]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--chains", type=int, default=4, help="chains per run (use a multiple of the rank count)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--max-steps", type=int, default=360)
    parser.add_argument("--workers", type=int, nargs="*", default=[1, 2], help="worker counts of one process")
    parser.add_argument("--ranks", type=int, nargs="*", default=[1, 2], help="rank counts (1 worker each)")
    args = parser.parse_args()

    print(f"machine: {machine_line()}")
    print(f"policy: tiny preset, random weights; {args.chains} chains per run, {args.max_steps} steps per subtask; "
          f"every run includes process start-up and policy loading")
    settings = [("workers", w) for w in args.workers] + [("ranks", r) for r in args.ranks]
    walls: dict[tuple[str, int], list[float]] = {s: [] for s in settings}
    chain_s: dict[tuple[str, int], list[float]] = {s: [] for s in settings}
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = build_checkpoint(Path(tmp) / "tiny")
        for r in range(args.repeats):
            for kind, n in settings:
                out = Path(tmp) / f"{kind}{n}-r{r}"
                run = run_workers if kind == "workers" else run_ranks
                walls[(kind, n)].append(run(ckpt, out, args.chains, args.max_steps, n))
                chain_s[(kind, n)].extend(_chain_seconds(out))
    rate = {s: args.chains / statistics.median(w) * 3600 for s, w in walls.items()}
    for kind, n in settings:
        line = (f"{kind}={n}: median {rate[(kind, n)]:.0f} chains/hour (walls {', '.join(f'{x:.1f}' for x in walls[(kind, n)])} s; "
                f"chain s median {statistics.median(chain_s[(kind, n)]):.2f})")
        base = rate.get((kind, 1))
        if base and n > 1:
            line += f"; scaling efficiency vs {kind}=1: {rate[(kind, n)] / (n * base):.0%}"
        print(line)
    print(f"machine after the runs: {machine_line()}")


if __name__ == "__main__":
    main()
