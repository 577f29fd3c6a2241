"""What the grounding objective adds to a training step of the ``tiny`` preset.

One optimizer step (loss, backward, AdamW) on the same synthetic batch at the quickstart's sizes (static
96x96, gripper 84x84, To=2, batch 32, labels for the 9 named objects in both cameras), alternating the
plain action loss, the action loss plus the grounding loss (weight > 0) and, with ``--frames N``, that plus
the grounding loss of N labelled still frames (``train.grounding_frames``, To = 1), and with ``--only`` the
grounding-only step of a pre-stage (``train.grounding_only_steps``: no action head), with ``--contrast N`` the
step with the grounding loss plus the instruction contrast over N of the play table's training sentences
(``train.instruction_contrast``, the text features cached as in training), ``--repeats`` rounds of
``--steps`` steps each; prints the median step time of each and their ratios. Run it beside other work
only for the ratios: the variants share the machine's state round by round.

    python benchmarks/grounding_cost.py --threads 2 --frames 16
    python benchmarks/grounding_cost.py --threads 2 --contrast 128
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import machine_line  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--weight", type=float, default=0.2)
    ap.add_argument("--frames", type=int, default=0, help="also time the step with N grounding frames beside it")
    ap.add_argument("--only", action="store_true",
                    help="also time the grounding-only step (the pre-stage's; with --frames, its frames too)")
    ap.add_argument("--contrast", type=int, default=0, metavar="N",
                    help="also time the grounded step plus the instruction contrast over N sentences")
    args = ap.parse_args(argv)

    import torch

    from robobert.policy import RoboBERTPolicy, make_preset
    from robobert.train.config import STAGE_FREEZING
    from robobert.task_model import OBJECTS

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    policy = RoboBERTPolicy(make_preset("tiny"))
    policy.set_action_stats({"min": -np.ones(7), "max": np.ones(7)})
    policy.freeze(STAGE_FREEZING["stage1"])
    policy.train()
    opt = torch.optim.AdamW(policy.trainable_parameters(), lr=1e-4)
    rng = np.random.default_rng(0)
    b, k = args.batch_size, len(OBJECTS)

    def labels(size):
        lab = np.zeros((b, 2, k, 3), np.float32)
        lab[..., :2] = rng.uniform(0, size, (b, 2, k, 2))
        lab[..., 2] = 1.0
        return torch.from_numpy(lab)

    batch = {"images": {"rgb_static": torch.from_numpy(rng.integers(0, 256, (b, 2, 96, 96, 3), dtype=np.uint8)),
                        "rgb_gripper": torch.from_numpy(rng.integers(0, 256, (b, 2, 84, 84, 3), dtype=np.uint8))},
             "actions": torch.from_numpy(rng.uniform(-1, 1, (b, 16, 7)).astype(np.float32)),
             "action_is_pad": torch.zeros(b, 16, dtype=torch.bool),
             "instruction": ["push the button" if i % 2 else "open the drawer" for i in range(b)],
             "object_labels": {"rgb_static": labels(96), "rgb_gripper": labels(84)},
             "target_object": torch.from_numpy(rng.integers(-1, k, b))}

    n = args.frames
    frames = {"images": {"rgb_static": torch.from_numpy(rng.integers(0, 256, (n, 1, 96, 96, 3), dtype=np.uint8)),
                         "rgb_gripper": torch.from_numpy(rng.integers(0, 256, (n, 1, 84, 84, 3), dtype=np.uint8))},
              "object_labels": {"rgb_static": labels(96)[:n, :1], "rgb_gripper": labels(84)[:n, :1]},
              "instruction": ["push the button"] * n, "target_object": torch.full((n,), 3)}

    from robobert.sim.tasks import TASKS, train_sentences

    pool = [(i, s) for i, t in enumerate(TASKS) for s in train_sentences(t)][: args.contrast]
    contrast = ([s for _, s in pool], torch.tensor([i for i, _ in pool]))

    def step(variant: str) -> None:
        weight = 0.0 if variant == "plain" else args.weight
        loss, _ = policy.loss(batch, grounding_weight=weight, action_loss=variant != "only")
        if variant in ("frames", "only") and n:
            loss = loss + weight * policy.frames_grounding_loss(frames)
        if variant == "contrast":
            loss = loss + 0.1 * policy.instruction_contrast_loss(*contrast)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    variants = (["plain", "grounded"] + (["frames"] if n else []) + (["only"] if args.only else [])
                + (["contrast"] if args.contrast else []))
    for v in variants:  # warm-up
        step(v)
    times: dict[str, list[float]] = {v: [] for v in variants}
    for _ in range(args.repeats):
        for v in times:
            t0 = time.perf_counter()
            for _ in range(args.steps):
                step(v)
            times[v].append((time.perf_counter() - t0) / args.steps)
    med = {v: statistics.median(t) for v, t in times.items()}
    names = {"plain": "action loss", "grounded": f"action + grounding (weight {args.weight})",
             "frames": f"action + grounding + {n} grounding frames",
             "only": "grounding only" + (f" + {n} grounding frames" if n else ""),
             "contrast": f"action + grounding + instruction contrast ({len(pool)} sentences)"}
    print(f"machine: {machine_line()}; torch threads {args.threads} (shared machine: compare the ratios)")
    print(f"tiny, batch {b}, static 96 + gripper 84, To 2; {args.repeats} rounds x {args.steps} steps, alternating")
    print("| variant | median s per step | ratio to the action loss | rounds |")
    print("|---|---:|---:|---|")
    for v in variants:
        print(f"| {names[v]} | {med[v]:.3f} | {med[v] / med['plain']:.3f} | {', '.join(f'{t:.3f}' for t in times[v])} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
