"""benchmarks/loader.py's baseline reads CALVIN's own files (uncompressed npz) and delivers what the
store side delivers: the same samples, normalised at the policy's input size."""

from __future__ import annotations

import importlib.util
import zipfile
from pathlib import Path

import pytest
import torch

LOADER = Path(__file__).resolve().parents[1] / "benchmarks" / "loader.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_loader", LOADER)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_baseline_reads_uncompressed_npz_and_matches_the_store(bench, tmp_path):
    from robobert.data import CalvinSource, SourceFrames, convert

    src = bench.write_dataset(tmp_path / "training", 96)
    files = sorted(src.glob("episode_*.npz"))
    assert files and all(bench.is_uncompressed(p) for p in files)
    with zipfile.ZipFile(files[0]) as z:
        assert {i.compress_type for i in z.infolist()} == {zipfile.ZIP_STORED}
    store = convert(src, tmp_path / "store", progress=False, workers=1)
    source = CalvinSource(src)
    windows = bench.store_dataset(store, None)
    frames = SourceFrames(source)
    raw = bench.AuthorsLoader(source, windows, frames.frame_ids, None)
    full = bench.AuthorsLoader(source, windows, frames.frame_ids, 224)
    ours = bench.store_dataset(store, 224)
    for i in (0, len(windows) // 2, len(windows) - 1):
        a, b = raw[i], windows[i]
        assert all(torch.equal(a["images"][c], b["images"][c]) for c in bench.CAMERAS)
        assert torch.equal(a["actions"], b["actions"]) and a["task"] == b["task"]
        got = full[i]["images"]["rgb_gripper"]
        assert tuple(got.shape) == (2, 3, 224, 224) and got.dtype == torch.float32
        pre = bench.ImagePreprocessor(bench.CLIP_MEAN, bench.CLIP_STD)
        mine = pre(ours[i]["images"]["rgb_gripper"], 224)
        step = 1.0 / 255 / min(bench.CLIP_STD) + 1e-4  # within one grey level after normalisation
        assert (mine - got).abs().max() <= step


def test_baseline_refuses_compressed_npz(bench, tmp_path):
    from robobert.data import CalvinSource, SourceFrames, SyntheticSpec, convert, make_calvin_dataset

    src = make_calvin_dataset(tmp_path / "training", SyntheticSpec(n_episodes=1, frames_per_episode=24, window=12,
                                                                   stride=12, full_keys=False))
    assert not bench.is_uncompressed(next(src.glob("episode_*.npz")))
    store = convert(src, tmp_path / "store", progress=False, workers=1)
    with pytest.raises(ValueError, match="compressed"):
        bench.AuthorsLoader(CalvinSource(src), bench.store_dataset(store, None), SourceFrames(CalvinSource(src)).frame_ids,
                            224)
