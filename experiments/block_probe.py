"""Does a trained policy's condition know where the named block is? A linear probe.

For the windows of tasks that name a block (lift_red_block_table, push_blue_block_right, ...) the
policy computes the condition its action head sees (``policy.observe``: vision, connector, fusion;
``(cond_dim,)`` per window, with the task's standard sentence). A ridge regression from that vector
to the named block's table position (x, y) at the window's last observed frame is fitted on
training windows and scored on held-out episodes: R^2 near 1 means the position is there, linearly,
and a policy that still misses the block fails in its action head; near 0 means the vision and
fusion do not deliver it. The same probe for the gripper's position (robot_obs[:3]) is the
reference of a quantity the policy certainly sees. In these windows the gripper is often on its way
to the block or holding it, so its position alone predicts the block's to some degree: the third
row fits the block's position from the true gripper position (no policy), the part a condition
that only knew where the gripper is could explain. The last two rows score the same two fits on the
held-out windows where the gripper is still more than ``--far`` (10 cm) from the block on the table
plane: there the gripper's position says little, and a condition that still locates the block sees it. R^2 depends on how much a coordinate varies, so
the table also gives each coordinate's held-out spread and the probe's error in centimetres. The
ridge strength is chosen by 5-fold cross-validation on the training windows only.

    python experiments/block_probe.py runs/x     # a run folder: run_config.json (or train/run_config.json), policy/
"""

from __future__ import annotations

import argparse
import os
import platform
from pathlib import Path

import numpy as np


def ridge_r2(x_train: np.ndarray, y_train: np.ndarray, x_test: np.ndarray, y_test: np.ndarray,
             alphas=(1e-2, 1e-1, 1.0, 10.0, 100.0, 1000.0), folds: int = 5, seed: int = 0) -> tuple[np.ndarray, float]:
    """Ridge regression ``(n, F) -> (n, K)``, strength by k-fold CV on the training rows; returns the
    held-out R^2 per target column ``(K,)`` and the chosen alpha. Features are standardised with the
    training rows' statistics."""
    mu, sd = x_train.mean(0), x_train.std(0) + 1e-6
    xt, xs = (x_train - mu) / sd, (x_test - mu) / sd
    ym = y_train.mean(0)

    def fit(x, y, alpha):
        return np.linalg.solve(x.T @ x + alpha * np.eye(x.shape[1]), x.T @ (y - y.mean(0))), y.mean(0)

    def r2(pred, y):
        return 1.0 - ((pred - y) ** 2).sum(0) / ((y - y.mean(0)) ** 2).sum(0).clip(1e-12)

    order = np.random.default_rng(seed).permutation(len(xt))
    parts = np.array_split(order, folds)
    scores = []
    for alpha in alphas:
        fold_scores = []
        for k in range(folds):
            val = parts[k]
            tr = np.concatenate([parts[j] for j in range(folds) if j != k])
            w, b = fit(xt[tr], y_train[tr], alpha)
            fold_scores.append(r2(xt[val] @ w + b, y_train[val]).mean())
        scores.append(np.mean(fold_scores))
    alpha = alphas[int(np.argmax(scores))]
    w, _ = fit(xt, y_train, alpha)
    return r2(xs @ w + ym, y_test), float(alpha)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", type=Path, help="run folder with run_config.json (or train/run_config.json) and policy/")
    p.add_argument("--max-windows", type=int, default=1500, help="training windows used to fit (a random subset)")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--far", type=float, default=0.10, help="gripper-to-block distance (m) of the last rows")
    args = p.parse_args()

    import torch

    from _run_folder import load_run
    from robobert.sim.symbolic import block_poses
    from robobert.sim.tasks import named_block

    cfg, train, val, policy = load_run(args.run, "standard", args.threads)
    if "scene_obs" not in train.frames.keys:
        raise SystemExit(f"{cfg.data.path}: the store has no scene_obs, so block positions are unknown")
    rng = np.random.default_rng(args.seed)

    def features(ds, limit):
        rows = [i for i, (pos, _) in enumerate(ds.index) if named_block(ds.annotations[int(pos)].task)]
        if not rows:
            raise SystemExit("no window of a task that names a block")
        if len(rows) > limit:
            rows = sorted(rng.choice(rows, size=limit, replace=False).tolist())
        conds, blocks, tcps = [], [], []
        for start in range(0, len(rows), args.batch_size):
            items = [ds[i] for i in rows[start: start + args.batch_size]]
            images = {c: torch.stack([it["images"][c] for it in items]) for c in policy.config.cameras}
            with torch.no_grad():
                emb, mask = policy.encode_instructions([it["instruction"] for it in items])
                conds.append(policy.observe(images, emb, mask).numpy())
            for i, it in zip(rows[start: start + args.batch_size], items):
                t = int(ds.index[i][1])
                scene = ds.frames.get("scene_obs", t, t + 1)[0]
                blocks.append(block_poses(scene)[named_block(it["task"])][:2])
                tcps.append(ds.frames.get("robot_obs", t, t + 1)[0, :3])
        return np.concatenate(conds), np.stack(blocks), np.stack(tcps)

    xtr, btr, ttr = features(train, args.max_windows)
    xva, bva, tva = features(val, max(args.max_windows // 3, 1))
    block_r2, block_alpha = ridge_r2(xtr, btr, xva, bva, seed=args.seed)
    tcp_r2, tcp_alpha = ridge_r2(xtr, ttr, xva, tva, seed=args.seed)
    from_tcp_r2, from_tcp_alpha = ridge_r2(ttr, btr, tva, bva, seed=args.seed)
    far = np.linalg.norm(tva[:, :2] - bva, axis=1) > args.far
    if far.sum() < 10:
        raise SystemExit(f"only {int(far.sum())} held-out windows with the gripper more than {args.far} m away")
    far_r2, _ = ridge_r2(xtr, btr, xva[far], bva[far], seed=args.seed)
    far_tcp_r2, _ = ridge_r2(ttr, btr, tva[far], bva[far], seed=args.seed)

    print(f"machine: {platform.machine()} {platform.system()}, {os.cpu_count()} CPUs, torch {torch.__version__}")
    print(f"run: {args.run}, {len(xtr)} training / {len(xva)} held-out windows of block tasks, "
          f"condition width {xtr.shape[1]}")
    print("| probed quantity | R^2 x | R^2 y | spread x / y (held-out std) | probe error x / y (RMSE) | ridge alpha |")
    print("|---|---:|---:|---:|---:|---:|")
    for name, r2, target, alpha in (("named block, table position", block_r2, bva, block_alpha),
                                    ("gripper (tcp) position", tcp_r2, tva[:, :2], tcp_alpha),
                                    ("named block, from the true gripper position alone", from_tcp_r2, bva,
                                     from_tcp_alpha),
                                    (f"named block, gripper > {100 * args.far:.0f} cm away ({int(far.sum())} "
                                     f"windows)", far_r2, bva[far], block_alpha),
                                    (f"named block, gripper > {100 * args.far:.0f} cm away, from the gripper "
                                     f"position alone", far_tcp_r2, bva[far], from_tcp_alpha)):
        std = target.std(0)
        rmse = np.sqrt(np.clip(1.0 - r2[:2], 0.0, None)) * std  # R^2 = 1 - MSE / variance
        print(f"| {name} | {r2[0]:.2f} | {r2[1]:.2f} | {100 * std[0]:.1f} / {100 * std[1]:.1f} cm | "
              f"{100 * rmse[0]:.1f} / {100 * rmse[1]:.1f} cm | {alpha:g} |")


if __name__ == "__main__":
    main()
