"""Does a policy hear the words that tell two tasks apart? Pairs of instructions, through the language connector
and through the first plan.

Two tables. The first gives, for pairs of the play table's tasks whose held-out sentences differ in one idea
(the direction of a push or a rotation, the colour of the block, on / off, open / close), the cosine similarity
of the frozen text encoder's mean token features and of the language connector's output (flattened): near 1, the
policy's condition cannot tell the pair apart. The second sets up ``--states`` seeded states in which a block can
be pushed (or rotated), plans the first action chunk for the ``_left`` and the ``_right`` instruction with the
same noise, and compares their difference with the difference that another noise draw makes for one instruction
(mean absolute difference of the raw actions over the chunk). A ratio under 1 says that the
instruction's direction changes the plan less than chance does.

    python experiments/instruction_pairs.py runs/quickstart/policy --scene A --states 12
"""

from __future__ import annotations

import argparse
import os
import platform
from pathlib import Path

PAIRS = [("push_pink_block_left", "push_pink_block_right"), ("rotate_red_block_left", "rotate_red_block_right"),
         ("move_slider_left", "move_slider_right"), ("push_pink_block_left", "push_red_block_left"),
         ("rotate_red_block_left", "rotate_blue_block_left"), ("push_pink_block_left", "rotate_pink_block_left"),
         ("rotate_red_block_left", "lift_red_block_table"), ("turn_on_led", "turn_off_led"),
         ("open_drawer", "close_drawer"), ("stack_block", "place_in_slider")]


def cosine(a, b) -> float:
    """Cosine similarity of two tensors, flattened."""
    import torch

    return float(torch.nn.functional.cosine_similarity(a.flatten().double(), b.flatten().double(), dim=0))


def pair_rows(policy, pairs, sentence) -> list[tuple[str, str, float, float]]:
    """-> per pair (task a, task b, text encoder mean-feature cosine, connector-output cosine) of the
    sentences ``sentence(task)``."""
    import torch

    rows = []
    with torch.no_grad():
        for a, b in pairs:
            feats = [policy.encode_instructions([sentence(t)]) for t in (a, b)]
            means = [(e * m[..., None]).sum(1) / m.sum(1, keepdim=True) for e, m in feats]
            queries = [policy.connector(e, m)[0] for e, m in feats]
            rows.append((a, b, cosine(*means), cosine(*queries)))
    return rows


def plan_gap(chunks: dict) -> tuple[float, float]:
    """``chunks[(direction, noise)]`` (T, A) arrays for directions "left" / "right" and noises 0 / 1 ->
    (mean |left - right| at noise 0, mean |noise 0 - noise 1| of the left instruction)."""
    import numpy as np

    return (float(np.abs(chunks["left", 0] - chunks["right", 0]).mean()),
            float(np.abs(chunks["left", 0] - chunks["left", 1]).mean()))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint", help="policy folder (config.json + model.safetensors)")
    p.add_argument("--scene", default="A")
    p.add_argument("--states", type=int, default=12, help="seeded states per kind of block task")
    p.add_argument("--static-size", type=int, default=96)
    p.add_argument("--gripper-size", type=int, default=84)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args(argv)
    if not Path(args.checkpoint).is_dir():
        raise SystemExit(f"{args.checkpoint} is not a policy folder")

    import numpy as np
    import torch

    from robobert.evaluate.envs import PlayTableEvalEnv
    from robobert.evaluate.policies import env_obs_to_policy_obs
    from robobert.policy import RoboBERTPolicy
    from robobert.sim.experts import ScriptedExpert
    from robobert.sim.recorder import prepare_state, run_expert_tasks
    from robobert.sim.tasks import eval_sentence

    torch.set_num_threads(args.threads)
    policy = RoboBERTPolicy.from_pretrained(args.checkpoint).eval()
    print(f"machine: {platform.machine()} {platform.system()}, {os.cpu_count()} CPUs, torch {torch.__version__}")
    print(f"checkpoint: {args.checkpoint}; held-out sentences")
    print("| task a | task b | text encoder cosine | connector cosine |")
    print("|---|---|---:|---:|")
    for a, b, text, conn in pair_rows(policy, PAIRS, eval_sentence):
        print(f"| {a} | {b} | {text:.3f} | {conn:.3f} |")

    env = PlayTableEvalEnv(scene=args.scene, seed=0, static_size=(args.static_size,) * 2,
                           gripper_size=(args.gripper_size,) * 2)
    expert = ScriptedExpert(env.env)
    cfg = policy.config
    print(f"\nfirst plan in scene {args.scene}, {args.states} seeded states per kind, mean |difference| of the raw "
          "actions over the chunk")
    print("| kind | left vs right instruction (same noise) | two noises (same instruction) | ratio |")
    print("|---|---:|---:|---:|")
    for kind in ("push", "rotate"):
        gaps = []
        for i in range(args.states):
            colour = ("red", "blue", "pink")[i % 3]
            run_expert_tasks(env.env, expert, prepare_state(env.env, f"{kind}_{colour}_block_left",
                                                            np.random.default_rng([7, i])))
            obs = env_obs_to_policy_obs(env.env.get_obs(), cfg.cameras, cfg.proprio_selection())
            images = {c: torch.as_tensor(obs["images"][c])[None, None] for c in cfg.cameras}
            proprio = (torch.as_tensor(obs["proprio"], dtype=torch.float32)[None, None] if cfg.proprio_dim else None)
            chunks = {}
            for direction in ("left", "right"):
                for noise in (0, 1):
                    gen = torch.Generator().manual_seed(noise)
                    chunks[direction, noise] = policy.predict_chunk(
                        images, eval_sentence(f"{kind}_{colour}_block_{direction}"), proprio, gen)[0].numpy()
            gaps.append(plan_gap(chunks))
        lang, noise = np.mean(gaps, axis=0)
        print(f"| {kind} | {lang:.4f} | {noise:.4f} | {lang / noise:.2f} |")
    env.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
