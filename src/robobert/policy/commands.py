"""``robobert info``: parameter counts of a policy preset or checkpoint, per component and per stage."""

from __future__ import annotations

import argparse

from robobert.policy.configuration import PRESETS, make_preset


def describe(policy) -> str:
    """A table of parameters per component and the trainable totals of each training stage."""
    from robobert.policy.policy import COMPONENTS, STAGES

    before = policy.stage
    counts = {}
    for stage in STAGES:
        policy.apply_freezing(stage)
        counts[stage] = policy.parameter_counts()
    policy.apply_freezing(before)
    cfg = policy.config
    lines = [f"policy {cfg.name!r}: cameras {list(cfg.cameras)}, action_dim {cfg.action_dim}, "
             f"proprio_dim {cfg.proprio_dim}, To={cfg.n_obs_steps} T={cfg.horizon} Ta={cfg.n_action_steps}",
             f"text encoder {cfg.text.encoder!r} ({'trainable' if cfg.text.trainable else 'frozen'}), vision "
             f"{cfg.vision.backbone} {cfg.vision.model if cfg.vision.backbone == 'clip' else ''}".rstrip(),
             "",
             f"{'component':<14}{'parameters':>14}" + "".join(f"{'trainable ' + s:>20}" for s in STAGES)]
    for comp in COMPONENTS:
        lines.append(f"{comp:<14}{counts['direct'][comp]['total']:>14,}"
                     + "".join(f"{counts[s][comp]['trainable']:>20,}" for s in STAGES))
    total = sum(c["total"] for c in counts["direct"].values())
    no_text = total - counts["direct"]["text_encoder"]["total"]
    lines.append(f"{'total':<14}{total:>14,}"
                 + "".join(f"{sum(c['trainable'] for c in counts[s].values()):>20,}" for s in STAGES))
    lines.append(f"{'without text':<14}{no_text:>14,}  ({no_text / 1e6:.1f}M)")
    return "\n".join(lines)


def _info(args: argparse.Namespace) -> int:
    from robobert.policy.policy import RoboBERTPolicy

    if args.checkpoint:
        policy = RoboBERTPolicy.from_pretrained(args.checkpoint)
    else:
        import torch

        # Built from configurations without weights (meta tensors): nothing is downloaded or initialised.
        with torch.device("meta"):
            policy = RoboBERTPolicy(make_preset(args.preset), pretrained=False)
    print(describe(policy))
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("info", help="parameter counts of a policy preset or checkpoint",
                              description="Print the parameter count of each policy component and the trainable "
                                          "total of each training stage (stage1, stage2, direct).")
    p.add_argument("--preset", choices=sorted(PRESETS), default="paper",
                   help="preset to build with random weights (default: paper)")
    p.add_argument("--checkpoint", default=None, help="a checkpoint folder instead of a preset")
    p.set_defaults(func=_info)
