"""Where a trained policy's spatial keypoints land, and how the instruction moves them: a picture.

For held-out windows of tasks that name a block (lift_red_block_table, ...), the policy's keypoints
(``fusion.keypoints``; docs/policy.md) are computed three times: with the task's standard sentence
and with the same sentence naming each other block (``lift red block table`` -> ``lift blue block
table``). Each camera's last frame of the window is drawn with the three sets of keypoints in the
colours of the blocks the sentences name, the true one circled. A policy whose keypoints follow the
instruction shows the three colours apart, near the blocks they name; with a vision encoder that
is not conditioned on language (no ``vision.language_film``) they coincide. Prints, per camera, how
far the keypoints move on average when only the block's name changes (pixels of the policy's input).

    python experiments/keypoint_overlay.py runs/x --out keypoints.png
"""

from __future__ import annotations

import argparse
import os
import platform
from pathlib import Path

import numpy as np

MARKER_RGB = {"red_block": (0.85, 0.12, 0.10), "blue_block": (0.10, 0.25, 0.85), "pink_block": (0.95, 0.45, 0.70)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", type=Path, help="run folder with run_config.json (or train/run_config.json) and policy/")
    p.add_argument("--out", type=Path, default=Path("keypoints.png"), help="PNG to write")
    p.add_argument("--windows", type=int, default=4, help="held-out block-task windows drawn (one row each)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    if args.windows < 1:
        raise SystemExit("--windows must be >= 1")

    import torch

    from _run_folder import load_run
    from robobert.data.language import standard_sentence
    from robobert.sim.scenes import BLOCKS
    from robobert.sim.tasks import named_block

    _, _, val, policy = load_run(args.run, "standard", args.threads)
    if policy.fusion.keypoints is None:
        raise SystemExit(f"{args.run}: the policy has no spatial keypoints (fusion.keypoints = 0)")
    rows = [i for i, (pos, _) in enumerate(val.index) if named_block(val.annotations[int(pos)].task)]
    if not rows:
        raise SystemExit("no held-out window of a task that names a block")
    rng = np.random.default_rng(args.seed)
    rows = sorted(rng.choice(rows, size=min(args.windows, len(rows)), replace=False).tolist())
    cams, k = policy.config.cameras, policy.config.fusion.keypoints

    drawn, shifts = [], {c: [] for c in cams}
    for i in rows:
        item = val[i]
        block = named_block(item["task"])
        order = [block] + [b for b in BLOCKS if b != block]
        sentences = [standard_sentence(item["task"].replace(block, b)) for b in order]
        images = {c: item["images"][c][None].expand(len(order), *item["images"][c].shape) for c in cams}
        with torch.no_grad():
            emb, mask = policy.encode_instructions(sentences)
            queries, qmask = policy.connector(emb, mask)
            tokens = policy.encode_images(images, policy.vision_film(queries, qmask))
            points = policy.fusion.keypoints(tokens)[:, -1].reshape(len(order), len(cams), k, 2).numpy()
        frames = {}
        for j, cam in enumerate(cams):
            frames[cam] = item["images"][cam][-1].numpy()
            side = policy.config.vision.size_for(cam) or frames[cam].shape[1]  # the policy's (square) input width
            shifts[cam].append(float(np.linalg.norm(points[1:, j] - points[:1, j], axis=-1).mean() * side / 2))
        drawn.append((item["task"], order, frames, points))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(drawn), len(cams), figsize=(3.2 * len(cams), 3.2 * len(drawn)), squeeze=False)
    for r, (task, order, frames, points) in enumerate(drawn):
        for j, cam in enumerate(cams):
            ax = axes[r][j]
            h, w = frames[cam].shape[:2]
            ax.imshow(frames[cam])
            for b_idx, b in enumerate(order):
                xy = (points[b_idx, j] + 1.0) / 2.0 * np.array([w, h])
                ax.scatter(xy[:, 0], xy[:, 1], s=28 if b_idx == 0 else 14, c=[MARKER_RGB[b]],
                           edgecolors="white" if b_idx == 0 else "none", linewidths=1.0)
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"{cam}: {task}" if j == 0 else cam, fontsize=8)
    fig.suptitle("keypoints per instruction; colour = block the sentence names, outlined = the task's own",
                 fontsize=9)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"machine: {platform.machine()} {platform.system()}, {os.cpu_count()} CPUs, torch {torch.__version__}")
    print(f"run: {args.run}, {len(drawn)} held-out windows, {k} keypoints per camera -> {args.out}")
    print("| camera | mean keypoint shift when only the block's name changes (pixels of the policy's input) |")
    print("|---|---:|")
    for cam in cams:
        print(f"| {cam} | {np.mean(shifts[cam]):.2f} |")


if __name__ == "__main__":
    main()
