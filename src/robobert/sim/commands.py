"""``robobert collect``, ``robobert grounding-frames`` and ``robobert sim-preview``: thin CLI wrappers over the
play table."""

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
    p.add_argument("--lights-apart", action="store_true",
                   help="with --fixture-jitter, move the LED and the lightbulb on their own rather than with "
                        "their button and switch (not in CALVIN)")
    p.add_argument("--random-looks", type=float, default=0.0, metavar="PROB",
                   help="give a demonstration's table and fixture bodies a random look (texture, tint, colour) with "
                        "probability PROB; what names an object keeps its colour (not in CALVIN; default 0)")
    p.add_argument("--overwrite", action="store_true",
                   help="delete an OUT/<split> folder this recorder did not write (e.g. a downloaded CALVIN split)")
    p.set_defaults(func=_collect)

    g = subparsers.add_parser(
        "grounding-frames", help="render labelled still frames in random fixture layouts (for the grounding loss)",
        description="Render play-table frames with the fixtures rearranged at random (button and switch traded "
                    "with probability --fixture-swap, every fixture moved by up to --fixture-jitter), random "
                    "object states and arm poses, with every named object's label in both cameras; no expert. "
                    "`robobert train --grounding-frames OUT` trains the grounding objective on them. Not in the "
                    "paper or CALVIN. Re-running the same command resumes.")
    g.add_argument("out", help="output folder")
    g.add_argument("--scenes", default="A,B,C", help="comma-separated scene variants (default A,B,C)")
    g.add_argument("--frames", type=int, default=20000, help="number of frames (default 20000)")
    g.add_argument("--static-size", type=parse_image_size, default=(96, 96),
                   help="static camera HxW (the training store's; default 96)")
    g.add_argument("--gripper-size", type=parse_image_size, default=(84, 84), help="gripper camera HxW")
    g.add_argument("--fixture-jitter", type=float, default=None, metavar="METRES",
                   help="move each fixture by up to this much (default: the most the table allows)")
    g.add_argument("--fixture-swap", type=float, default=0.5, metavar="PROB",
                   help="probability that the button and the switch trade places (default 0.5)")
    g.add_argument("--lights-apart", action="store_true",
                   help="move the LED and the lightbulb on their own rather than with their button and switch")
    g.add_argument("--random-colours", type=float, default=0.5, metavar="PROB",
                   help="probability that a frame's table tint and fixture colour are random (default 0.5)")
    g.add_argument("--workers", type=int, default=1, help="parallel worker processes")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--overwrite", action="store_true", help="replace frames of other settings in OUT")
    g.set_defaults(func=_grounding_frames)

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
                        fixture_jitter=args.fixture_jitter, fixture_swap=args.fixture_swap,
                        fixture_lights_apart=args.lights_apart, random_looks=args.random_looks)
    root = collect(cfg, overwrite=args.overwrite)
    print(f"wrote {root}")
    return 0


def _grounding_frames(args) -> int:
    from robobert.sim.grounding_frames import GroundingFramesConfig, render_grounding_frames

    try:
        extra = {} if args.fixture_jitter is None else {"fixture_jitter": args.fixture_jitter}
        cfg = GroundingFramesConfig(scenes=parse_scenes(args.scenes), frames=args.frames,
                                    static_size=args.static_size, gripper_size=args.gripper_size,
                                    fixture_swap=args.fixture_swap, lights_apart=args.lights_apart,
                                    random_colours=args.random_colours,
                                    seed=args.seed, workers=args.workers, **extra)
        frames = render_grounding_frames(cfg, args.out, overwrite=args.overwrite)
    except (ValueError, FileExistsError) as e:
        print(f"robobert grounding-frames: error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {frames.root} ({len(frames)} frames)")
    return 0


def _preview(args) -> int:
    from robobert.sim.preview import write_previews

    paths = write_previews(Path(args.out), parse_scenes(args.scenes), seed=args.seed,
                           static_size=args.static_size, gripper_size=args.gripper_size)
    for path in paths:
        print(path)
    return 0
