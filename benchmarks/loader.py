"""Training samples per second through the real DataLoader: per-frame npz (as the official code
reads CALVIN) versus the converted store, on the same synthetic CALVIN-format dataset.

    python benchmarks/loader.py                     # 20,480 frames at CALVIN resolution
    python benchmarks/loader.py --frames 4096 --runs 3 --workers 2 --cache /tmp/bench_calvin

Both paths use the same ``WindowDataset`` (To=2, T=16, shuffled, batch 32); only the frame
backend differs (``SourceFrames`` decodes one npz per frame, ``Store`` slices memory-mapped
arrays). Also printed: the conversion time and the batched augmentation cost on this CPU.
Figures are medians over ``--runs`` runs; the machine is named in the output.
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import torch
from torch.utils.data import DataLoader, RandomSampler

from robobert.data import (AugmentConfig, Augmenter, CalvinSource, SourceFrames, Store, SyntheticSpec, convert,
                           is_store, make_calvin_dataset)
from robobert.data.datasets import make_pool
from robobert.data.windows import WindowDataset


def dataset(frames, cameras=("rgb_static", "rgb_gripper")) -> WindowDataset:
    pool = make_pool(frames.annotations, "natural", ())
    return WindowDataset(frames, frames.annotations, pool, cameras, n_obs_steps=2, horizon=16)


def samples_per_second(ds: WindowDataset, batch: int, workers: int, batches: int, seed: int) -> float:
    g = torch.Generator().manual_seed(seed)
    sampler = RandomSampler(ds, replacement=True, num_samples=batch * (batches + 2 + 4 * workers), generator=g)
    loader = DataLoader(ds, batch_size=batch, sampler=sampler, num_workers=workers,
                        prefetch_factor=4 if workers else None)
    it = iter(loader)
    next(it)  # worker start-up and first batch are not counted
    t0 = time.perf_counter()
    n = 0
    for _ in range(batches):
        n += len(next(it)["task"])
    dt = time.perf_counter() - t0
    del it
    return n / dt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=20480, help="frames of the synthetic dataset (>= 20k for the claim)")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--workers", type=int, default=2, help="DataLoader workers")
    ap.add_argument("--npz-batches", type=int, default=6)
    ap.add_argument("--store-batches", type=int, default=150)
    ap.add_argument("--cache", default="", help="folder to keep the dataset and store between runs")
    args = ap.parse_args()
    torch.set_num_threads(1)

    root = Path(args.cache) if args.cache else Path(tempfile.mkdtemp(prefix="robobert_bench_"))
    src, dst = root / "training", root / "store"
    episodes = max(1, args.frames // 1024)
    spec = SyntheticSpec(n_episodes=episodes, frames_per_episode=args.frames // episodes, window=64, stride=32,
                         scenes=("A", "B", "C") if episodes >= 3 else ())
    print(f"machine: {platform.machine()} {platform.processor() or platform.platform()}, "
          f"{os.cpu_count()} CPUs, torch {torch.__version__}, python {platform.python_version()}")
    if not (src / "ep_start_end_ids.npy").is_file():
        t = time.perf_counter()
        make_calvin_dataset(src, spec, workers=os.cpu_count() or 1, progress=True)
        print(f"generated {spec.n_episodes * spec.frames_per_episode} frames in {time.perf_counter() - t:.0f} s")
    npz_bytes = sum(p.stat().st_size for p in src.glob("episode_*.npz"))
    conv_s = float("nan")
    if not is_store(dst):
        t = time.perf_counter()
        convert(src, dst, workers=os.cpu_count() or 1, overwrite=dst.exists())
        conv_s = time.perf_counter() - t
    store = Store(dst)
    store_bytes = sum(p.stat().st_size for p in dst.glob("*.npy"))
    print(f"dataset: {store.n_frames} annotated frames (200x200 + 84x84 RGB), {len(store.annotations)} windows; "
          f"npz {npz_bytes / 1e9:.2f} GB, store {store_bytes / 1e9:.2f} GB; "
          + (f"conversion {conv_s:.1f} s" if conv_s == conv_s else "store reused from --cache"))

    npz_ds, store_ds = dataset(SourceFrames(CalvinSource(src))), dataset(store)
    assert len(npz_ds) == len(store_ds)
    rows = []
    for name, ds, nb in (("npz per frame", npz_ds, args.npz_batches), ("store (memmap)", store_ds, args.store_batches)):
        for w in sorted({0, args.workers}):
            runs = [samples_per_second(ds, args.batch, w, nb if w else max(2, nb // 2), seed=r) for r in range(args.runs)]
            rows.append((name, w, statistics.median(runs), runs))
    print(f"\nDataLoader, batch {args.batch}, To=2 T=16, shuffled, median of {args.runs} runs (samples/s):")
    for name, w, med, runs in rows:
        print(f"  {name:16s} workers={w}: {med:9.1f}   runs {[round(r, 1) for r in runs]}")
    best = {n: max(m for nn, _, m, _ in rows if nn == n) for n in ("npz per frame", "store (memmap)")}
    for w in sorted({0, args.workers}):
        a = next(m for n, ww, m, _ in rows if n == "npz per frame" and ww == w)
        b = next(m for n, ww, m, _ in rows if n == "store (memmap)" and ww == w)
        print(f"  speed-up at workers={w}: {b / a:.1f}x")
    print(f"  best: store {best['store (memmap)']:.0f} vs npz {best['npz per frame']:.0f} samples/s")

    batch = next(iter(DataLoader(store_ds, batch_size=args.batch, shuffle=True)))
    aug = Augmenter(AugmentConfig(translate=True))
    times = []
    for r in range(args.runs + 1):
        g = torch.Generator().manual_seed(r)
        t = time.perf_counter()
        out = aug.images(batch, g)
        out["lang_emb"] = torch.zeros(args.batch, 8, 384)
        aug.mixup(out, g)
        times.append(time.perf_counter() - t)
    med = statistics.median(times[1:])
    print(f"\naugmentations (all four, batch {args.batch}, 1 CPU thread): {med * 1e3:.1f} ms per batch "
          f"= {args.batch / med:.0f} samples/s")
    if not args.cache:
        shutil.rmtree(root)


if __name__ == "__main__":
    main()
