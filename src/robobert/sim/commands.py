"""``robobert collect`` and ``robobert sim-preview``: thin CLI wrappers over the play table."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from robobert.sim.scenes import parse_scenes


def parse_image_size(text: str) -> tuple[int, int]:
    """"HxW" or "N" (square) -> (height, width), for image-size options."""
    try:
        parts = [int(v) for v in text.lower().split("x")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HxW or N, got {text!r}") from None
    if len(parts) == 1:
        parts = parts * 2
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"expected HxW or N, got {text!r}")
    return parts[0], parts[1]


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "collect", help="record scripted demonstrations in the play table (CALVIN's on-disk format)",
        description="Record scripted-expert demonstrations of the built-in play table into OUT/<split>/ in "
                    "CALVIN's format (one npz per frame, ep_start_end_ids.npy, scene_info.npy, "
                    "lang_annotations/auto_lang_ann.npy). Re-running the same command resumes.")
    p.add_argument("out", help="dataset folder (the split is written to OUT/<split>/)")
    p.add_argument("--scenes", default="A,B,C", help="comma-separated scene variants (default A,B,C)")
    p.add_argument("--tasks", default="all", help="'all' or comma-separated task names")
    p.add_argument("--episodes-per-task", type=int, default=4, help="demonstrations per task and scene")
    p.add_argument("--follow-up-tasks", "--chain", dest="follow_up_tasks", type=int, default=0, metavar="K",
                   help="extra random tasks chained after each demo's task (--chain: the same)")
    p.add_argument("--workers", type=int, default=1, help="parallel worker processes")
    p.add_argument("--split", default="training", choices=("training", "validation"))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--noise", type=float, default=0.05, help="std of the expert's action noise")
    p.add_argument("--static-size", type=parse_image_size, default=(200, 200), help="static camera HxW")
    p.add_argument("--gripper-size", type=parse_image_size, default=(84, 84), help="gripper camera HxW")
    p.add_argument("--depth", action="store_true", help="also store depth_static / depth_gripper")
    p.add_argument("--lang-emb", choices=("zeros", "minilm"), default="zeros",
                   help="language.emb of auto_lang_ann.npy: zeros or real MiniLM embeddings")
    p.add_argument("--fixture-jitter", type=float, default=0.0, metavar="METRES",
                   help="move the drawer, button and switch of each demonstration by up to this much in x and y "
                        "(not in CALVIN; default 0)")
    p.add_argument("--fixture-swap", type=float, default=0.0, metavar="PROB",
                   help="let the button and the switch of a demonstration trade places with probability PROB "
                        "(not in CALVIN; default 0)")
    p.add_argument("--overwrite", action="store_true",
                   help="delete an OUT/<split> folder this recorder did not write (e.g. a downloaded CALVIN split)")
    p.set_defaults(func=_collect)

    q = subparsers.add_parser("sim-preview", help="PNGs of both cameras for each play-table scene variant")
    q.add_argument("out", help="output folder")
    q.add_argument("--scenes", default="A,B,C,D")
    q.add_argument("--seed", type=int, default=0)
    q.add_argument("--static-size", type=parse_image_size, default=(200, 200))
    q.add_argument("--gripper-size", type=parse_image_size, default=(84, 84))
    q.set_defaults(func=_preview)


def _collect(args) -> int:
    # loaded when the verb runs, not for `robobert --help`
    from robobert.sim.recorder import CollectConfig, collect
    from robobert.sim.tasks import parse_tasks

    try:
        return _run_collect(args, CollectConfig, collect, parse_scenes, parse_tasks)
    except (ValueError, RuntimeError) as e:
        print(f"robobert collect: error: {e}", file=sys.stderr)
        return 2


def _run_collect(args, CollectConfig, collect, parse_scenes, parse_tasks) -> int:
    cfg = CollectConfig(out=args.out, split=args.split, scenes=parse_scenes(args.scenes), tasks=parse_tasks(args.tasks),
                        episodes_per_task=args.episodes_per_task, follow_up_tasks=args.follow_up_tasks,
                        workers=args.workers,
                        seed=args.seed, noise=args.noise, static_size=args.static_size,
                        gripper_size=args.gripper_size, depth=args.depth, lang_emb=args.lang_emb,
                        fixture_jitter=args.fixture_jitter, fixture_swap=args.fixture_swap)
    root = collect(cfg, overwrite=args.overwrite)
    print(f"wrote {root}")
    return 0


def _preview(args) -> int:
    from robobert.sim.preview import write_previews

    paths = write_previews(Path(args.out), parse_scenes(args.scenes), seed=args.seed,
                           static_size=args.static_size, gripper_size=args.gripper_size)
    for path in paths:
        print(path)
    return 0
