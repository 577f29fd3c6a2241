"""Training samples per second delivered to the model: the converted store against a loader built as
the authors' code reads CALVIN, with equal work on both sides, at 0 and N DataLoader workers.

    python benchmarks/loader.py                      # 2,048 frames at CALVIN resolution, 0 and 2 workers
    python benchmarks/loader.py --frames 4096 --runs 3 --workers 2 --cache /tmp/bench_calvin

The baseline (``AuthorsLoader``) reads what CALVIN writes, uncompressed ``np.savez`` files, one per
frame: per sample it opens the To=2 observation frames' npz, takes the T=16 actions from one array
extracted beforehand, and resizes and normalises each camera's frames to 224x224 float (CLIP
statistics) in ``__getitem__``, so that work runs in the workers. The store side delivers the same
samples to the model (the same windows, batch 32, shuffled): frames sliced from memory-mapped arrays,
resized to 224 on uint8 in the workers (``DataConfig.image_sizes``), then normalised as one batch
in the main process (the policy's ``ImagePreprocessor``); the clock stops when the model-ready
float batch exists. Also printed: the decode-only ratio (raw frames, nothing resized) and the
store with the resize in the main process (how the training step did it before ``image_sizes``).
Figures are medians over ``--runs`` runs; the machine and its load are named in the output.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import sys
import tempfile
import time
import zipfile
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader, Dataset, RandomSampler

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _machine import machine_line  # noqa: E402

from robobert.data import CalvinSource, SourceFrames, Store, SyntheticSpec, convert, is_store, make_calvin_dataset  # noqa: E402
from robobert.data.calvin import frame_path  # noqa: E402
from robobert.data.datasets import make_pool  # noqa: E402
from robobert.data.windows import WindowDataset  # noqa: E402
from robobert.policy.configuration import CLIP_MEAN, CLIP_STD  # noqa: E402
from robobert.policy.vision import ImagePreprocessor  # noqa: E402

CAMERAS = ("rgb_static", "rgb_gripper")
SIZE = 224


def write_dataset(root: Path, frames: int) -> Path:
    """A synthetic CALVIN split at ``root`` written as CALVIN writes it: uncompressed npz per frame."""
    episodes = max(1, frames // 512)
    spec = SyntheticSpec(n_episodes=episodes, frames_per_episode=frames // episodes, window=64, stride=32,
                         scenes=("A", "B", "C") if episodes >= 3 else (), full_keys=False, compressed=False)
    return make_calvin_dataset(root, spec, workers=os.cpu_count() or 1)


def is_uncompressed(path: Path) -> bool:
    """True when every member of the npz at ``path`` is stored, not deflated (``np.savez``)."""
    with zipfile.ZipFile(path) as z:
        return all(info.compress_type == zipfile.ZIP_STORED for info in z.infolist())


class AuthorsLoader(Dataset):
    """The same samples as ``WindowDataset(SourceFrames(source))``, read the way the authors' dataset does.

    ``size`` None: decode only (raw uint8 frames). Refuses compressed npz: the baseline is CALVIN's files.
    """

    def __init__(self, source: CalvinSource, samples: WindowDataset, frame_ids: np.ndarray, size: int | None,
                 n_obs_steps: int = 2, horizon: int = 16):
        first = frame_path(source.path, int(frame_ids[0]))
        if not is_uncompressed(first):
            raise ValueError(f"{first} is compressed; the authors' loader is measured on CALVIN's uncompressed npz")
        self.root, self.size, self.to, self.horizon = source.path, size, n_obs_steps, horizon
        self.index, self.annotations, self.frame_ids = samples.index, samples.annotations, frame_ids
        # the actions of every frame, extracted once into one array (their pre-extracted action file)
        self.actions = np.stack([np.load(frame_path(self.root, int(f)))["rel_actions"] for f in frame_ids])
        self.mean = torch.tensor(CLIP_MEAN).view(3, 1, 1)
        self.std = torch.tensor(CLIP_STD).view(3, 1, 1)

    def __len__(self) -> int:
        return len(self.index)

    def _image(self, x: np.ndarray) -> torch.Tensor:
        t = torch.from_numpy(x)
        if self.size is None:
            return t
        t = t.permute(2, 0, 1).float().div_(255.0)[None]
        t = F.interpolate(t, size=(self.size, self.size), mode="bilinear", align_corners=False, antialias=True)[0]
        return (t - self.mean) / self.std

    def __getitem__(self, i: int) -> dict:
        pos, t = (int(v) for v in self.index[i])
        a = self.annotations[pos]
        o0 = t - self.to + 1
        frames: dict[str, list[torch.Tensor]] = {c: [] for c in CAMERAS}
        for row in range(o0, t + 1):  # one npz per observation frame
            with np.load(frame_path(self.root, int(self.frame_ids[row]))) as z:
                for c in CAMERAS:
                    frames[c].append(self._image(z[c]))
        n = min(self.horizon, a.end - o0 + 1)
        acts = self.actions[o0:o0 + n]
        if n < self.horizon:
            acts = np.concatenate([acts, np.repeat(acts[-1:], self.horizon - n, axis=0)])
        return {"images": {c: torch.stack(v) for c, v in frames.items()}, "actions": torch.from_numpy(acts),
                "task": a.task}


def store_dataset(store: Store, size: int | None) -> WindowDataset:
    pool = make_pool(store.annotations, "natural", ())
    sizes = {c: size for c in CAMERAS} if size else {}
    return WindowDataset(store, store.annotations, pool, CAMERAS, n_obs_steps=2, horizon=16, use_proprio=False,
                         image_sizes=sizes)


def model_ready(batch: dict, pre: ImagePreprocessor | None, size: int | None) -> None:
    """The store side's share of the work in the main process: uint8 frames -> normalised float at ``size``."""
    if pre is None:
        return
    for x in batch["images"].values():
        pre(x.reshape(-1, *x.shape[2:]), size)


def samples_per_second(ds: Dataset, batch: int, workers: int, batches: int, seed: int,
                       pre: ImagePreprocessor | None = None, size: int | None = None) -> float:
    g = torch.Generator().manual_seed(seed)
    sampler = RandomSampler(ds, replacement=True, num_samples=batch * (batches + 2 + 4 * workers), generator=g)
    loader = DataLoader(ds, batch_size=batch, sampler=sampler, num_workers=workers,
                        prefetch_factor=4 if workers else None)
    it = iter(loader)
    model_ready(next(it), pre, size)  # worker start-up and the first batch are not counted
    t0 = time.perf_counter()
    n = 0
    for _ in range(batches):
        b = next(it)
        model_ready(b, pre, size)
        n += len(b["task"])
    dt = time.perf_counter() - t0
    del it
    return n / dt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=2048, help="frames of the synthetic dataset")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--workers", type=int, default=2, help="DataLoader workers (also measured: 0)")
    ap.add_argument("--batches", type=int, default=4, help="timed batches per run")
    ap.add_argument("--cache", default="", help="folder to keep the dataset and store between runs")
    args = ap.parse_args()
    torch.set_num_threads(1)

    root = Path(args.cache) if args.cache else Path(tempfile.mkdtemp(prefix="robobert_bench_"))
    src, dst = root / "training", root / "store"
    print(f"machine: {machine_line()}")
    if not (src / "ep_start_end_ids.npy").is_file():
        write_dataset(src, args.frames)
    if not is_store(dst):
        convert(src, dst, workers=os.cpu_count() or 1, overwrite=dst.exists(), progress=False)
    store = Store(dst)
    source = CalvinSource(src)
    frames = SourceFrames(source)
    npz = sorted(src.glob("episode_*.npz"))
    print(f"dataset: {store.n_frames} annotated frames (200x200 + 84x84 RGB), {len(store.annotations)} windows; "
          f"uncompressed npz, {np.mean([p.stat().st_size for p in npz[:64]]) / 1024:.0f} KiB per frame")

    windows = store_dataset(store, None)
    pre = ImagePreprocessor(CLIP_MEAN, CLIP_STD)
    variants = [
        ("decode only", "authors' loader", lambda: AuthorsLoader(source, windows, frames.frame_ids, None), None, None),
        ("decode only", "store", lambda: store_dataset(store, None), None, None),
        ("to the model at 224", "authors' loader", lambda: AuthorsLoader(source, windows, frames.frame_ids, SIZE),
         None, None),
        ("to the model at 224", "store, resize in the workers", lambda: store_dataset(store, SIZE), pre, SIZE),
        ("to the model at 224", "store, resize in the main process", lambda: store_dataset(store, None), pre, SIZE),
    ]
    built = {(kind, name): make() for kind, name, make, _, _ in variants}
    assert all(len(ds) == len(windows) for ds in built.values())
    results: dict[tuple[str, str, int], list[float]] = {}
    for r in range(args.runs):  # alternate the variants within every run
        for w in sorted({0, args.workers}):
            for kind, name, _, p, size in variants:
                rate = samples_per_second(built[(kind, name)], args.batch, w, args.batches, seed=r, pre=p, size=size)
                results.setdefault((kind, name, w), []).append(rate)
    print(f"\nsamples/s delivered, batch {args.batch}, To=2 T=16, shuffled, median of {args.runs} runs "
          f"(load average now {os.getloadavg()[0]:.1f}):")
    print("| work | loader | " + " | ".join(f"workers={w}" for w in sorted({0, args.workers})) + " |")
    print("|---|---|" + "---:|" * len({0, args.workers}))
    med = {k: statistics.median(v) for k, v in results.items()}
    for kind, name, *_ in variants:
        print(f"| {kind} | {name} | " + " | ".join(f"{med[(kind, name, w)]:.0f}" for w in sorted({0, args.workers}))
              + " |")
    for w in sorted({0, args.workers}):
        full = med[("to the model at 224", "store, resize in the workers", w)] / \
            med[("to the model at 224", "authors' loader", w)]
        dec = med[("decode only", "store", w)] / med[("decode only", "authors' loader", w)]
        print(f"workers={w}: store / authors' loader {full:.2f}x with the resize to 224 (decode only: {dec:.2f}x)")
    if not args.cache:
        shutil.rmtree(root)


if __name__ == "__main__":
    main()
