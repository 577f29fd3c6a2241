"""Conversion throughput over ranks: frames per second of ``robobert convert`` as one process and as
N ``--shard I/N`` processes side by side (the last merging), on a synthetic CALVIN-format split at
CALVIN's resolution (one ``episode_XXXXXXX.npz`` per frame with every key CALVIN writes: 200x200 and
84x84 RGB, depth, tactile, actions; written with ``np.savez_compressed``). Also: the merge alone (the
parts concatenated into the store), in MB/s. Settings alternate within each of ``--repeats`` rounds;
medians are printed with the machine. docs/scale.md extrapolates its conversion table from the
per-frame cost printed here.

    python benchmarks/convert_speed.py --frames 2048 --repeats 3 --ranks 1 2
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import machine_line  # noqa: E402


def _convert(src: Path, dst: Path, workers: int, extra: list[str]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "robobert.cli", "convert", str(src), str(dst), "--workers",
                             str(workers), "--quiet", *extra], env={**os.environ, "OMP_NUM_THREADS": "1"},
                            stdout=subprocess.DEVNULL)


def run_ranks(src: Path, dst: Path, ranks: int, workers: int) -> float:
    t0 = time.perf_counter()
    procs = [_convert(src, dst, workers, ["--shard", f"{i}/{ranks}"] if ranks > 1 else []) for i in range(ranks)]
    codes = [p.wait() for p in procs]
    if any(codes) or not (dst / "manifest.json").is_file():
        raise SystemExit(f"a rank failed (exit codes {codes}) or no store at {dst}")
    return time.perf_counter() - t0


def merge_seconds(src: Path, dst: Path, ranks: int) -> tuple[float, int]:
    """Seconds of the merge alone (parts written first, in-process) and the bytes it copied."""
    from robobert.data.convert import make_plan, write_chunks
    from robobert.data.convert_ranks import merge, part_chunks, parts_dir
    from robobert.ranks import Shard

    plan = make_plan(src)
    for i in range(ranks):
        write_chunks(plan, parts_dir(dst) / Shard(i, ranks).name, part_chunks(plan.n_chunks, Shard(i, ranks)),
                     progress=False)
    size = sum(p.stat().st_size for p in parts_dir(dst).rglob("*.npy"))
    t0 = time.perf_counter()
    merge(plan, dst)
    return time.perf_counter() - t0, size


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=2048)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--ranks", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--workers", type=int, default=2, help="decoding threads per rank")
    parser.add_argument("--cache", help="keep the synthetic split here between runs")
    args = parser.parse_args()

    from robobert.data import SyntheticSpec, Store, make_calvin_dataset

    print(f"machine: {machine_line()}")
    tmp = tempfile.mkdtemp()
    try:
        src = Path(args.cache or tmp) / f"calvin-{args.frames}" / "training"
        if not (src / "ep_start_end_ids.npy").is_file():
            episodes = max(2, args.frames // 512)
            spec = SyntheticSpec(n_episodes=episodes, frames_per_episode=args.frames // episodes, window=64,
                                 stride=32)
            make_calvin_dataset(src, spec, workers=os.cpu_count() or 1, progress=False)
        walls: dict[int, list[float]] = {r: [] for r in args.ranks}
        frames = 0
        for rep in range(args.repeats):
            for r in args.ranks:
                dst = Path(tmp) / f"store-{r}-{rep}"
                walls[r].append(run_ranks(src, dst, r, args.workers))
                frames = Store(dst).n_frames
                shutil.rmtree(dst)
        print(f"source: {src.parent.name}, {frames} frames kept in the store; {args.workers} decoding threads per rank; "
              f"every run includes process start-up")
        base = frames / statistics.median(walls[args.ranks[0]])
        for r in args.ranks:
            rate = frames / statistics.median(walls[r])
            line = (f"ranks={r}: median {rate:.0f} frames/s = {1000 / rate:.2f} ms/frame "
                    f"(walls {', '.join(f'{x:.1f}' for x in walls[r])} s)")
            if r > 1 and args.ranks[0] == 1:
                line += f"; scaling efficiency vs ranks=1: {rate / (r * base):.0%}"
            print(line)
        merges = [merge_seconds(src, Path(tmp) / f"merge-{rep}", max(args.ranks)) for rep in range(args.repeats)]
        secs = statistics.median(m[0] for m in merges)
        print(f"merge of {max(args.ranks)} parts alone: median {secs:.2f} s for {merges[0][1] / 1e6:.0f} MB "
              f"= {merges[0][1] / 1e6 / secs:.0f} MB/s ({1000 * secs / frames:.3f} ms/frame; copy + checksums)")
        print(f"machine after the runs: {machine_line()}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
