"""CLI verbs of the data area: ``robobert convert`` and ``robobert augment-preview``."""

from __future__ import annotations

import argparse
import sys

from robobert.data.convert import make_plan
from robobert.data.sources import DataError


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("convert", help="convert a dataset (CALVIN split folder, play-table recording, ...) "
                                              "into the fast store",
                              description="Convert the annotated windows of SRC into a store at DST. "
                                          "Resumable: re-run the same command after an interruption.")
    p.add_argument("src", help="dataset folder, e.g. task_ABC_D/training")
    p.add_argument("dst", help="store folder to create")
    p.add_argument("--format", default="auto", help="source format: auto (detect; default), calvin, or a registered robot format (lerobot, plain)")
    p.add_argument("--scenes", default="", help="comma-separated scenes to keep, e.g. A,B,C (needs scene_info.npy)")
    p.add_argument("--chunk-frames", type=int, default=256, help="frames per durable chunk (resume granularity)")
    p.add_argument("--workers", type=int, default=4, help="threads decoding frames")
    p.add_argument("--overwrite", action="store_true", help="replace an existing store at DST once the new one is complete")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--shard", metavar="I/N",
                   help="write only rank I's part of N (a SLURM array: $SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT); "
                        "under torchrun / accelerate launch the rank comes from RANK and WORLD_SIZE. The last "
                        "rank to finish merges the parts into DST")
    p.add_argument("--merge", action="store_true", help="only merge the ranks' finished parts (DST.parts) into DST")
    p.set_defaults(func=_convert)

    q = subparsers.add_parser("augment-preview", help="write a PNG grid of one window under each augmentation")
    q.add_argument("store", help="store folder written by `robobert convert`")
    q.add_argument("--out", default="augment_preview.png", help="PNG file to write")
    q.add_argument("--index", type=int, default=0, help="sample index in the store's windows")
    q.add_argument("--seed", type=int, default=0)
    q.set_defaults(func=_preview)


def _convert(args: argparse.Namespace) -> int:
    from robobert.data.convert_ranks import convert_shard, merge  # with robobert.ranks: not needed for --help
    from robobert.ranks import Shard

    scenes = tuple(s.strip() for s in args.scenes.split(",") if s.strip())
    try:
        shard = Shard.resolve(args.shard)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:
        if args.merge:
            store = merge(make_plan(args.src, args.format, scenes, args.chunk_frames), args.dst)
        else:
            store = convert_shard(args.src, args.dst, shard, format=args.format, scenes=scenes,
                                  chunk_frames=args.chunk_frames, workers=args.workers, overwrite=args.overwrite,
                                  progress=not args.quiet)
    except DataError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if store is None:
        print(f"rank {shard.index} of {shard.count}: its part is written; the last rank to finish merges "
              f"(or run: robobert convert SRC DST --merge)")
        return 0
    print(f"store {store.path}: {store.n_frames} frames, {len(store.annotations)} annotated windows, "
          f"cameras {', '.join(store.cameras)}")
    return 0


def _preview(args: argparse.Namespace) -> int:
    from robobert.data.preview import write_preview

    try:
        path = write_preview(args.store, args.out, index=args.index, seed=args.seed)
    except (DataError, IndexError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {path}")
    return 0
