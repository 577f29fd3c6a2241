"""``robobert quickstart`` on the command line: its options, the plan they give (:func:`config_from_args`) and
the speed that plan starts from (:func:`planned_speed`)."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Callable

from robobert.config import ConfigError, int_list, require
from robobert.policy.configuration import GROUNDING_CONDITIONS, GROUNDING_TARGETS
import robobert.quickstart.budget as budget
from robobert.quickstart.config import (DEFAULT_BOUNDARY_REPEATS, DEFAULT_BUDGET_MINUTES, DEFAULT_FIXTURE_JITTER,
                                        DEFAULT_FIXTURE_SWAP, DEFAULT_GROUNDING_FRAMES, DEFAULT_GROUNDING_WEIGHT, DEFAULT_MIXUP,
                                        DEFAULT_INSTRUCTION_CONTRAST, DEFAULT_PROPRIO_DIM, DEFAULT_PROPRIO_DROPOUT, DEFAULT_RANDOM_LOOKS,
                                        DEFAULT_UNET_WIDTHS, LEARNING_RATE, QUICKSTART_CONFIG, QuickstartConfig)
from robobert.quickstart.phases import run_quickstart

def register(subparsers) -> None:
    p = subparsers.add_parser(
        "quickstart",
        help="record demos, train the tiny preset through both stages, evaluate in the unseen scene D",
        description=__doc__.split("\n\n")[0] + " Re-running the same command resumes.",
    )
    p.add_argument("--out", default="runs/quickstart", help="output folder (default runs/quickstart)")
    p.add_argument("--budget", type=float, default=DEFAULT_BUDGET_MINUTES, metavar="MINUTES",
                   help="time budget in minutes on 2 CPU cores; scales demos, steps and chains (default 40)")
    p.add_argument("--workers", type=int, default=2, help="worker processes for collection and evaluation")
    for name, typ in (("episodes-per-task", int), ("steps-stage1", int), ("steps-stage2", int), ("chains", int),
                      ("max-steps", int), ("batch-size", int), ("obs-steps", int), ("video-chains", int),
                      ("seed", int), ("static-size", int), ("gripper-size", int)):
        p.add_argument(f"--{name}", type=typ, default=None, help="override the budget's plan")
    p.add_argument("--follow-up-tasks", "--chain", dest="follow_up_tasks", type=int, default=None, metavar="K",
                   help="extra recorded tasks chained after each demonstration's task (--chain: the same; "
                        "override the budget's plan)")
    p.add_argument("--boundary-repeats", type=int, default=None, metavar="N",
                   help="draw the training windows at the start of a subtask recorded right after another task N "
                        "times per epoch, where a chain's later subtasks start (not in the paper; default "
                        f"{DEFAULT_BOUNDARY_REPEATS}: once)")
    p.add_argument("--proprio-dim", type=int, default=None, metavar="P",
                   help="give the policy the first P values of the robot state (7: tcp position and Euler angles, "
                        f"gripper width; not in the paper; default {DEFAULT_PROPRIO_DIM})")
    p.add_argument("--proprio-indices", type=lambda v: list(int_list(v)), default=None, metavar="I,J,...",
                   help="give the policy these values of the robot state instead of the first P (sets P; e.g. "
                        "2,3,4,5,6: the tcp's height, Euler angles and gripper width, not where the hand is)")
    p.add_argument("--proprio-dropout", type=float, default=None, metavar="PROB",
                   help="replace a training sample's robot state by its mean with probability PROB, so that the "
                        f"policy must look rather than act from the state alone (not in the paper; default "
                        f"{DEFAULT_PROPRIO_DROPOUT:g}; 0: never)")
    p.add_argument("--instruction-contrast", type=float, default=None, metavar="W",
                   help="weight of the instruction contrast: the language connector learns to keep the tasks' "
                        "instructions apart, so that a direction word reaches the action head (not in the paper; "
                        f"default {DEFAULT_INSTRUCTION_CONTRAST:g}; 0: off)")
    p.add_argument("--lr", type=float, default=None, metavar="LR",
                   help=f"peak learning rate of both training stages (default {LEARNING_RATE:g})")
    p.add_argument("--tasks", default=None, help="'all' or comma-separated task names (default all)")
    p.add_argument("--no-augment", action="store_true", help="train without the paper's augmentations")
    p.add_argument("--mixup", action=argparse.BooleanOptionalAction, default=None,
                   help="robotic mixup among the augmentations (the paper's; --no-mixup: salt-and-pepper and colour "
                        "jitter alone; "
                        f"default {'on' if DEFAULT_MIXUP else 'off'})")
    p.add_argument("--mirror", type=float, nargs="?", const=0.5, default=None, metavar="PROB",
                   help="also train on left-right mirrored samples with probability PROB (default 0.5; not in "
                        "the paper; the play table's layouts B and D are mirrors of A and C)")
    p.add_argument("--fixture-jitter", type=float, default=None, metavar="METRES",
                   help="record each demonstration with the drawer, button and switch moved by up to this much "
                        f"in x and y (not in CALVIN; default {DEFAULT_FIXTURE_JITTER}; 0: the scenes' own places)")
    p.add_argument("--fixture-swap", type=float, default=None, metavar="PROB",
                   help="record each demonstration with the button and the switch trading places with probability "
                        f"PROB (not in CALVIN; default {DEFAULT_FIXTURE_SWAP}; 0: the scenes' own layouts)")
    p.add_argument("--lights-apart", dest="fixture_lights_apart", action=argparse.BooleanOptionalAction,
                   default=None,
                   help="move the LED and the lightbulb on their own rather than with their button and switch, in "
                        "the jittered demonstrations and the grounding frames (not in CALVIN; on by default, off "
                        "with --no-lights-apart or --fixture-jitter 0 without grounding frames)")
    p.add_argument("--random-looks", type=float, default=None, metavar="PROB",
                   help="record a demonstration with a random table texture or tint and fixture colour with probability "
                        f"PROB; what names an object keeps its colour (not in CALVIN; default {DEFAULT_RANDOM_LOOKS})")
    p.add_argument("--threads", type=int, default=None,
                   help="torch threads of training and of each evaluation worker (default: from the free cores)")
    p.add_argument("--grounding-weight", type=float, default=None, metavar="W",
                   help="train the vision encoder to locate the named objects too, with this weight beside the action "
                        f"loss (robobert.policy.grounding; not in the paper; default {DEFAULT_GROUNDING_WEIGHT}; 0: off)")
    p.add_argument("--grounding-frames", type=int, default=None, metavar="N",
                   help="render N labelled still frames in random fixture layouts after the demonstrations and train "
                        "the grounding loss on them too (robobert.sim.grounding_frames; not in the paper; default "
                        f"{DEFAULT_GROUNDING_FRAMES}; 0: none)")
    p.add_argument("--grounding-frames-per-batch", type=int, default=None, metavar="N",
                   help="grounding frames beside every training batch (default 16)")
    p.add_argument("--grounding-condition", choices=GROUNDING_CONDITIONS, default=None,
                   help="give the action head the grounding readout's positions: of the instruction's object "
                        "(target), it and the gripper's (target+gripper, the default), every named object's (all), "
                        "or none")
    p.add_argument("--grounding-target", choices=GROUNDING_TARGETS, default=None,
                   help="how the readout finds the instruction's object: its own map (map) or the named objects' "
                        "positions chosen by a classifier of the instruction (named, the default)")
    p.add_argument("--grounding-only-steps", type=int, default=None, metavar="N",
                   help="train the grounding loss alone for N steps before stage 1 (a pre-stage; needs a grounding "
                        "weight > 0; its time comes out of training's share; default 0)")
    p.add_argument("--pretrained-grounding", default=None, metavar="NAME|FILE|none",
                   help="what the language connector, the CNN and the grounding readout start from: the weights "
                        "shipped for the play table (playtable, the default; robobert/assets/README.md), a file of "
                        "`robobert export-grounding`, or none (learnt from scratch, as before 2026-12-24)")
    p.add_argument("--unet-widths", type=lambda v: list(int_list(v)), default=None, metavar="C1,C2,...",
                   help="the action head's UNet channel widths, one per level (default "
                        f"{','.join(map(str, DEFAULT_UNET_WIDTHS))}; the tiny preset's: 64,128,256)")
    p.add_argument("--speed", type=float, default=None, metavar="FACTOR",
                   help="this machine's training step time over the reference machine's, for the plan (default: "
                        "measured, about 10 s; a resumed run keeps its own; given, it also stands for --no-replan)")
    p.add_argument("--replan", action=argparse.BooleanOptionalAction, default=None,
                   help="size the training steps again when training starts, for the speed that recording and "
                        "conversion ran at (default on; --no-replan: the plan's steps)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_cli)


def config_from_args(args: argparse.Namespace) -> QuickstartConfig:
    """``--budget``'s plan with every option the command line gave (quickstart and ablate share it)."""
    overrides = {k: v for k, v in vars(args).items()
                 if k in {f.name for f in dataclasses.fields(QuickstartConfig)} and v is not None
                 and k not in ("budget_minutes", "workers", "out")}
    if getattr(args, "no_augment", False):
        overrides["augment"] = False
    if overrides.get("proprio_indices"):  # the values named are the policy's proprio, however many
        overrides.setdefault("proprio_dim", len(overrides["proprio_indices"]))
    if (overrides.get("fixture_jitter") == 0 and not overrides.get("grounding_frames", DEFAULT_GROUNDING_FRAMES)
            and "fixture_lights_apart" not in overrides):
        overrides["fixture_lights_apart"] = False  # nothing moves the lights then: the default does not apply
    if overrides.get("speed") is not None:  # a speed given on the command line is the plan's, not a first guess
        overrides.setdefault("replan", False)
    elif not {"steps_stage1", "steps_stage2"} <= set(overrides):
        overrides["speed"] = planned_speed(Path(args.out), getattr(args, "threads", None))
    return budget.plan(args.budget, workers=args.workers, out=args.out, **overrides)


def planned_speed(out: Path, threads: int | None = None, log: Callable[[str], None] = print) -> float:
    """The ``speed`` the plan of ``out`` uses: a resumed quickstart's own (from its saved config), else
    :func:`measure_speed` now (printed)."""
    saved = out / QUICKSTART_CONFIG
    if saved.is_file():
        return QuickstartConfig.load(saved).speed
    speed = round(budget.measure_speed(threads), 3)
    reference = budget.REFERENCE_STEP_SECONDS
    log(f"[robobert] a tiny training step takes {speed * reference:.2f} s here ({speed:.2f} x the reference machine's "
        f"{reference:.2f} s): the plan's training steps are sized for that until recording and "
        f"conversion are timed (--speed to set it)")
    return speed


def _cli(args: argparse.Namespace) -> int:
    try:
        require(args.threads is None or args.threads >= 1, f"--threads must be >= 1, got {args.threads}")
        cfg = config_from_args(args)
        summary = run_quickstart(cfg, progress=not args.quiet, threads=args.threads)
    except (ConfigError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"average length in scene {cfg.eval_scene}: {summary['summary']['avg_len']:.2f} of 5")
    return 0

