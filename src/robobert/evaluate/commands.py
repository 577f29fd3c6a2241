"""``robobert eval``: CALVIN's long-horizon evaluation from the command line (a thin layer over
:func:`robobert.evaluate.runner.evaluate`)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from robobert.config import ConfigError
from robobert.evaluate.rollout import EP_LEN
from robobert.evaluate.sequences import NUM_CHAINS
from robobert.sim.commands import parse_image_size


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "eval",
        help="long-horizon evaluation (CALVIN's protocol) on the play table or the real calvin_env",
        description=(
            "Evaluate a checkpoint on the first N of CALVIN's fixed chains of 5 subtasks: the policy is "
            "reset before every subtask, gets the task's evaluation sentence, has at most 360 steps, and "
            "the chain stops at its first failure. Re-running the same command resumes: finished chains "
            "are kept in OUT/chains.jsonl."
        ),
    )
    p.add_argument("checkpoint", nargs="?", help="checkpoint folder (config.json + model.safetensors)")
    p.add_argument("--env", choices=("playtable", "calvin"), default="playtable")
    p.add_argument("--scene", default="D", help="play-table scene A..D (default: the unseen D)")
    p.add_argument("--chains", type=int, default=NUM_CHAINS, help="evaluate the first N fixed chains (default 1000)")
    p.add_argument("--workers", type=int, default=1, help="parallel worker processes")
    p.add_argument("--video-chains", "--video", dest="video_chains", type=int, default=0, metavar="N",
                   help="record videos of the first N chains (--video: the same)")
    p.add_argument("--video-format", choices=("gif", "mp4"), default="gif")
    p.add_argument("--max-steps", type=int, default=EP_LEN, help="step limit per subtask (default 360)")
    p.add_argument(
        "--policy",
        choices=("checkpoint", "expert", "noop"),
        default="checkpoint",
        help="what to evaluate: the checkpoint, the play table's scripted experts, or a do-nothing policy",
    )
    p.add_argument("--calvin-dataset", help="--env calvin: a CALVIN split folder (e.g. task_D_D/validation)")
    p.add_argument("--out", help="output folder (default: CHECKPOINT/eval-ENV-SCENE, or runs/eval-POLICY-ENV-SCENE)")
    p.add_argument("--static-size", type=parse_image_size, default=None,
                   help="static camera HxW (default: the size the checkpoint's demonstrations were recorded at, "
                        "from its demonstrations.json; without that record CALVIN's 200x200); the play table "
                        "renders at it, --env calvin checks it against the split's camera")
    p.add_argument("--gripper-size", type=parse_image_size, default=None,
                   help="gripper camera HxW (default: the demonstrations' size, else 84x84)")
    p.add_argument("--video-size", type=parse_image_size, default=(360, 480),
                   help="play table: HxW of the render-only view in the videos (default 360x480)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=None,
                   help="torch threads per worker (default: the free cores shared among the workers; printed)")
    p.add_argument("--backend", choices=("auto", "torch", "onnxruntime"), default="auto",
                   help="inference backend (default auto: onnxruntime when installed, unless the CPU runs the "
                        "config's bf16 natively; printed at start)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.add_argument("--shard", metavar="I/N",
                   help="evaluate only rank I's share of N (a SLURM array: $SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT); "
                        "under torchrun / accelerate launch the rank comes from RANK and WORLD_SIZE")
    p.add_argument("--merge", metavar="OUT",
                   help="only write the report of OUT from its ranks' parts (what the last rank does by itself)")
    p.set_defaults(func=run)


def default_out(args: argparse.Namespace) -> Path:
    where = f"{args.env}-{args.scene}" if args.env == "playtable" else "calvin"
    if args.policy == "checkpoint":
        return Path(args.checkpoint) / f"eval-{where}"
    return Path("runs") / f"eval-{args.policy}-{where}"


def _merge(out: Path) -> int:
    # the runner (multiprocessing, the environments) and the report load when the verb runs, not for --help
    from robobert.evaluate.report import markdown_table
    from robobert.evaluate.runner import CONFIG_FILE, EvalConfig, merge, report_title

    try:
        summary = merge(out)
        cfg = EvalConfig.load(out / CONFIG_FILE)
    except (ValueError, FileNotFoundError, ImportError) as e:
        print(f"robobert eval --merge: {e}", file=sys.stderr)
        return 2
    print(markdown_table(summary, report_title(cfg)))
    print(f"results: {out / 'results.json'}  table: {out / 'results.md'}  chart: {out / 'success_by_length.png'}")
    return 0


def run(args: argparse.Namespace) -> int:
    from robobert.evaluate.report import markdown_table
    from robobert.evaluate.runner import EvalConfig, evaluate, report_title
    from robobert.ranks import Shard
    from robobert.runtime.threads import choose_threads

    if args.merge:
        return _merge(Path(args.merge))
    try:
        shard = Shard.resolve(args.shard)
    except ValueError as e:
        print(f"robobert eval: {e}", file=sys.stderr)
        return 2
    if args.policy == "checkpoint":
        if not args.checkpoint:
            print("robobert eval: give a CHECKPOINT folder (or --policy expert|noop)", file=sys.stderr)
            return 2
        if not Path(args.checkpoint).is_dir():
            print(f"robobert eval: checkpoint folder not found: {args.checkpoint}", file=sys.stderr)
            return 2

    try:
        threads = choose_threads(args.threads, workers=max(1, min(args.workers, args.chains)))
        cfg = EvalConfig(
            env=args.env,
            scene=args.scene,
            chains=args.chains,
            workers=args.workers,
            max_steps=args.max_steps,
            video_chains=args.video_chains,
            video_format=args.video_format,
            policy=args.policy,
            checkpoint=str(Path(args.checkpoint).resolve()) if args.checkpoint and args.policy == "checkpoint" else None,
            calvin_dataset=args.calvin_dataset,
            seed=args.seed,
            device=args.device,
            torch_threads=threads.threads,
            backend=args.backend,
            static_size=args.static_size,
            gripper_size=args.gripper_size,
            video_size=args.video_size,
        )
    except (ConfigError, ValueError) as e:
        print(f"robobert eval: {e}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else default_out(args)
    import torch

    torch.set_num_threads(cfg.torch_threads)  # workers set their own
    print(f"[robobert] {threads.describe()}")
    try:
        summary = evaluate(cfg, out, progress=not args.no_progress, shard=shard)
    except (ValueError, FileNotFoundError, ImportError, RuntimeError) as e:  # ConfigError is a ValueError
        print(f"robobert eval: {e}", file=sys.stderr)
        return 2
    if summary is None:
        print(f"rank {shard.index} of {shard.count}: its chains are done; the last rank to finish writes the "
              f"report (or run: robobert eval --merge {out})")
        return 0
    print(markdown_table(summary, report_title(cfg)))
    print(f"results: {out / 'results.json'}  table: {out / 'results.md'}  charts: {out / 'success_by_length.png'}, "
          f"{out / 'success_by_task.png'}")
    return 0
