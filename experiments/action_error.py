"""Where a trained policy's held-out action error lies: per action dimension, against that dimension's
own variance, and how often the sampled gripper command has the demonstrated sign.

The ratio MSE / variance is 1 for a predictor that always outputs the dimension's mean and 2 for a
sampler that ignores the observation (drawing from the dimension's marginal); a sampler that knows
the demonstrated action gets 0. A ratio near or above 1 means little of that dimension is read from
the observation. ``--language other`` gives each held-out window the sentence of another trained
task (the next one in a fixed shuffle of them): if the error barely rises, the policy does not
read the instruction. Reads a finished quickstart (or any run folder with
``train/run_config.json`` and ``policy/``), samples chunks for ``--batches`` held-out batches with a
fixed seed and prints the table with the machine it ran on.

    python experiments/action_error.py runs/quickstart --batches 6
    python experiments/action_error.py runs/quickstart --batches 6 --language other
"""

from __future__ import annotations

import argparse
import os
import platform
from pathlib import Path


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", type=Path, help="a quickstart output folder (train/run_config.json, policy/)")
    p.add_argument("--batches", type=int, default=6)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--language", choices=["own", "other"], default="own",
                   help="own: the window's sentence; other: a sentence of another task")
    args = p.parse_args()

    import numpy as np
    import torch
    from torch.utils.data import DataLoader

    from _run_folder import load_run

    _, train, val, policy = load_run(args.run, "natural", args.threads)
    loader = DataLoader(val, batch_size=args.batch_size, shuffle=True,
                        generator=torch.Generator().manual_seed(args.seed))
    gen = torch.Generator().manual_seed(args.seed)
    # another task's sentence comes from the tasks the policy was trained on: the one after the window's
    # task in a fixed shuffle of them (the first when the window's task is not among them)
    order = [train.pool.tasks[i] for i in np.random.default_rng(args.seed).permutation(len(train.pool.tasks))]
    if args.language == "other" and len(order) < 2:
        raise SystemExit(f"--language other needs two trained tasks, the run has {order}")

    def other(task: str) -> str:
        return order[(order.index(task) + 1) % len(order) if task in order else 0]

    sq, spread, agree = [], [], []
    with torch.no_grad():
        for i, batch in enumerate(loader):
            if i >= args.batches:
                break
            sentences = list(batch["instruction"])
            if args.language == "other":
                sentences = [train.pool.choose(other(t), 0.0) for t in batch["task"]]
            pred = policy.predict_chunk(batch["images"], sentences, proprio=batch.get("proprio"),
                                        generator=gen)                          # (B, T, A) raw actions
            target, valid = batch["actions"], ~batch["action_is_pad"]           # (B, T, A), (B, T)
            sq.append(((pred - target) ** 2)[valid].numpy())                    # (n, A)
            spread.append(target[valid].numpy())
            agree.append((torch.sign(pred[..., -1]) == torch.sign(target[..., -1]))[valid].numpy())
    sq, spread, agree = np.concatenate(sq), np.concatenate(spread), np.concatenate(agree)
    mse, var = sq.mean(0), spread.var(0)

    print(f"machine: {platform.machine()} {platform.system()}, {os.cpu_count()} CPUs, torch {torch.__version__}")
    print(f"run: {args.run.name}, {len(spread)} held-out action steps ({args.batches} batches of {args.batch_size}), "
          f"language: {'each window its own sentence' if args.language == 'own' else 'another task sentence'}")
    print("| dim | sampled-action MSE | variance of the dim | MSE / variance |")
    print("|---:|---:|---:|---:|")
    for d, (m, v) in enumerate(zip(mse, var)):
        ratio = f"{m / v:.2f}" if v > 1e-8 else "(constant)"
        print(f"| {d} | {m:.4f} | {v:.4f} | {ratio} |")
    print(f"gripper command with the demonstrated sign: {agree.mean():.1%} of steps")
    print(f"sampled-action MSE over all dimensions: {sq.mean():.4f}")


if __name__ == "__main__":
    main()
