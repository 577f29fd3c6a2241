"""Conversion over ranks: real rank processes on a CALVIN-format fixture give a store byte-identical
to one process; a rank that died resumes alone; the merge by hand names what is missing."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from robobert.cli import main
from robobert.data import CalvinSource, DataError, Store, SyntheticSpec, convert, make_calvin_dataset
from robobert.data.convert import make_plan, write_chunks
from robobert.data.convert_ranks import convert_shard, merge, part_chunks, parts_dir
from robobert.ranks import Shard

SPEC = SyntheticSpec(n_episodes=5, frames_per_episode=30, window=12, stride=10, static_size=24,
                     gripper_size=12, scenes=("A", "B"), first_frame=200)
CHUNK = 16


@pytest.fixture(scope="module")
def calvin(tmp_path_factory) -> Path:
    return make_calvin_dataset(tmp_path_factory.mktemp("calvin") / "training", SPEC)


@pytest.fixture(scope="module")
def one(calvin, tmp_path_factory) -> Path:
    return convert(calvin, tmp_path_factory.mktemp("one") / "store", chunk_frames=CHUNK, progress=False).path


def _files(store: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(store.iterdir())}


def _cli(calvin: Path, dst: Path, *extra: str) -> list[str]:
    return ["convert", str(calvin), str(dst), "--chunk-frames", str(CHUNK), "--workers", "1", "--quiet", *extra]


def test_part_chunks_split_the_rows_evenly():
    assert [part_chunks(10, Shard(i, 3)) for i in range(3)] == [range(0, 3), range(3, 6), range(6, 10)]
    assert [len(part_chunks(1, Shard(i, 3))) for i in range(3)] == [0, 0, 1]  # more ranks than chunks


def test_two_rank_processes_give_the_one_process_store_byte_for_byte(calvin, one, tmp_path):
    dst = tmp_path / "store"
    env = {k: v for k, v in os.environ.items() if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK")}
    procs = [subprocess.Popen([sys.executable, "-m", "robobert.cli", *_cli(calvin, dst)],
                              env={**env, "RANK": str(r), "WORLD_SIZE": "2", "LOCAL_RANK": str(r)},  # as torchrun
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for r in range(2)]
    outputs = [p.communicate(timeout=180)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outputs
    # one rank merged; the other left its part to it, or (both parts done before either took the lock)
    # found the store merged when it took the lock: never both left it, never a rank silent
    assert sum("its part is written" in o for o in outputs) <= 1, outputs
    assert all("its part is written" in o or f"store {dst}" in o for o in outputs), outputs
    assert _files(dst) == _files(one)
    assert not parts_dir(dst).exists() and not Path(f"{dst}.partial").exists()
    Store(dst, verify=True)


def test_both_ranks_done_at_once_one_merges_and_the_other_finds_the_store(calvin, one, tmp_path, monkeypatch):
    """Both parts complete before either rank takes the lock: the first merges (and removes the
    parts), the second finds the store merged and returns it, leaving no lock folder behind."""
    import robobert.data.convert_ranks as convert_ranks

    dst, plan = tmp_path / "store", make_plan(calvin, chunk_frames=CHUNK)
    real_lock, order = convert_ranks.folder_lock, []

    def other_rank_first(folder):  # rank 1 has written its part; rank 0 finishes and merges before its lock
        if not order:
            order.append("rank 0")
            order.append(convert_ranks.convert_part(plan, dst, Shard(0, 2), workers=1, progress=False))
        return real_lock(folder)

    monkeypatch.setattr(convert_ranks, "folder_lock", other_rank_first)
    found = convert_ranks.convert_part(plan, dst, Shard(1, 2), workers=1, progress=False)
    assert isinstance(order[1], Store) and order[1].path == dst       # rank 0 merged
    assert found is not None and found.path == dst                     # rank 1 found it merged
    assert _files(dst) == _files(one)
    assert not parts_dir(dst).exists()


def test_a_rank_that_died_resumes_alone_and_the_last_rank_merges(calvin, one, tmp_path, monkeypatch):
    dst = tmp_path / "store"
    n_chunks = make_plan(calvin, chunk_frames=CHUNK).n_chunks
    mine = part_chunks(n_chunks, Shard(1, 3))
    assert len(mine) >= 2

    class Died(RuntimeError):
        pass

    def die(c):
        if c == mine.start:
            raise Died

    with pytest.raises(Died):
        convert_shard(calvin, dst, Shard(1, 3), chunk_frames=CHUNK, progress=False, on_chunk=die)
    assert convert_shard(calvin, dst, Shard(0, 3), chunk_frames=CHUNK, progress=False) is None
    with pytest.raises(DataError, match=r"rank\(s\) 1, 2 of 3"):
        merge(make_plan(calvin, chunk_frames=CHUNK), dst)
    assert main(_cli(calvin, dst, "--shard", "2/3")) == 0              # rank 2 (CLI): still rank 1 missing
    assert not dst.exists()
    reads = []
    orig = CalvinSource.read_frame
    monkeypatch.setattr(CalvinSource, "read_frame", lambda self, i: reads.append(i) or orig(self, i))
    store = convert_shard(calvin, dst, Shard(1, 3), chunk_frames=CHUNK, progress=False)
    assert store is not None and store.path == dst                     # rank 1 completed the set: it merged
    lo, hi = mine.start * CHUNK, mine.stop * CHUNK
    assert len(reads) == (hi - lo) - CHUNK                             # only its chunks not yet durable were read
    assert _files(dst) == _files(one)
    # every rank run again afterwards finds the store done
    assert convert_shard(calvin, dst, Shard(0, 3), chunk_frames=CHUNK, progress=False).path == dst


def test_merge_by_hand_after_the_ranks(calvin, one, tmp_path, capsys):
    dst = tmp_path / "store"
    plan = make_plan(calvin, chunk_frames=CHUNK)
    for r in range(2):  # the parts written, the merge not run (as an array whose merge step is its own job)
        write_chunks(plan, parts_dir(dst) / Shard(r, 2).name, part_chunks(plan.n_chunks, Shard(r, 2)), progress=False)
    assert main(_cli(calvin, dst, "--merge")) == 0
    assert _files(dst) == _files(one)
    assert main(_cli(calvin, tmp_path / "nothing", "--merge")) == 2
    assert "no rank parts" in capsys.readouterr().err
    assert main(_cli(calvin, tmp_path / "x", "--shard", "3/2")) == 2
