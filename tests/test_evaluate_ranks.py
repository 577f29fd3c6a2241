"""Evaluation over ranks: real rank processes, each with its share of the chains, merged into the
report one process writes; a killed rank re-run alone; ``robobert eval`` under torchrun."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from robobert.cli import main
from robobert.evaluate.runner import PARTS_DIR, RESULTS_FILE, EvalConfig, evaluate, load_finished, merge
from robobert.evaluate.sequences import EvalChain
from robobert.ranks import Shard, rank_device
from test_evaluate_loop import STATE, TASKS, CountingEnv, SolverPolicy

CHAINS = [EvalChain(i, STATE, TASKS) for i in range(6)]
ENV_LOG: list[CountingEnv] = []


class SeededPolicy(SolverPolicy):
    """Fails a subtask with probability 0.35, drawn from NumPy's global generator at every reset: the
    result of a chain is a function of the seed the runner gives that chain, nothing else."""

    def __init__(self, delay: float = 0.0):
        super().__init__()
        self.delay = delay

    def reset(self):
        super().reset()
        self.fails = set(TASKS) if np.random.random() < 0.35 else set()

    def act(self, obs, instruction):
        time.sleep(self.delay)
        return super().act(obs, instruction)


def counting_env(cfg):
    env = CountingEnv()
    ENV_LOG.append(env)
    return env


def seeded_policy(cfg, env):
    return SeededPolicy()


def slow_policy(cfg, env):
    return SeededPolicy(delay=0.05)


def _cfg(**kw):
    return EvalConfig(policy="noop", chains=len(CHAINS), total_chains=1000, seed=3, max_steps=10, **kw)


def _rank(out: str, index: int, count: int, slow: bool = False) -> None:  # a rank process
    evaluate(_cfg(), out, counting_env, slow_policy if slow else seeded_policy, chains=CHAINS, progress=False,
             shard=Shard(index, count))


def _start_ranks(out: Path, count: int, slow: bool = False) -> list:
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_rank, args=(str(out), i, count, slow)) for i in range(count)]
    for p in procs:
        p.start()
    return procs


def _doc(folder: Path) -> dict:
    doc = json.loads((folder / "results.json").read_text())
    for key in ("wall_seconds_this_run", "chains_run_this_run"):
        doc["meta"].pop(key)
    for chain in doc["chains"]:
        chain.pop("seconds")  # wall time: the only field that may differ
    return doc


def test_two_rank_processes_give_the_one_process_report(tmp_path):
    one = evaluate(_cfg(), tmp_path / "one", counting_env, seeded_policy, chains=CHAINS, progress=False)
    assert 0 < one["avg_len"] < 5, "the seeded policy must both fail and succeed for the check to mean something"
    procs = _start_ranks(tmp_path / "two", 2)
    for p in procs:
        p.join(timeout=120)
    assert [p.exitcode for p in procs] == [0, 0]
    two = tmp_path / "two"
    parts = {p.name: sorted(load_finished(p)) for p in (two / PARTS_DIR).glob("*.jsonl")}
    assert parts == {"rank-0-of-2.jsonl": [0, 2, 4], "rank-1-of-2.jsonl": [1, 3, 5]}
    assert not (two / RESULTS_FILE).exists()
    # the last rank to finish merged: the same chains, summary, settings, table and chart as one process
    assert _doc(two) == _doc(tmp_path / "one")
    for name in ("results.md", "success_by_length.png", "success_by_task.png"):
        assert (two / name).read_bytes() == (tmp_path / "one" / name).read_bytes(), name
    # an explicit merge (a SLURM job after the array) writes the same report again
    (two / "results.json").unlink()
    assert merge(two, chains=CHAINS) == one
    assert _doc(two) == _doc(tmp_path / "one")


def test_a_killed_rank_is_rerun_alone_without_redoing_or_losing_chains(tmp_path):
    out = tmp_path / "run"
    procs = _start_ranks(out, 2, slow=True)
    part = out / PARTS_DIR / "rank-1-of-2.jsonl"
    deadline = time.time() + 120
    while time.time() < deadline and not (part.is_file() and part.read_text().count("\n") >= 1):
        time.sleep(0.02)
    procs[1].kill()                                                    # rank 1 dies after its first chain
    procs[1].join(timeout=30)
    procs[0].join(timeout=120)
    assert procs[0].exitcode == 0
    assert not (out / "results.json").exists(), "rank 0 must not merge while rank 1's chains are missing"
    before = sorted(load_finished(part))
    assert 1 <= len(before) < 3
    with pytest.raises(ValueError, match=r"re-run rank\(s\) 1 of 2"):
        merge(out, chains=CHAINS)
    ENV_LOG.clear()
    summary = evaluate(_cfg(), out, counting_env, seeded_policy, chains=CHAINS, progress=False, shard=Shard(1, 2))
    assert sum(e.resets for e in ENV_LOG) == 3 - len(before)           # only its unfinished chains ran
    lines = [json.loads(x)["index"] for x in part.read_text().splitlines()]
    assert sorted(lines) == [1, 3, 5]                                  # each once: none redone, none lost
    one = evaluate(_cfg(), tmp_path / "one", counting_env, seeded_policy, chains=CHAINS, progress=False)
    assert summary == one and _doc(out) == _doc(tmp_path / "one")
    # a later single-process run over the same folder finds every chain done in the parts
    ENV_LOG.clear()
    assert evaluate(_cfg(), out, counting_env, seeded_policy, chains=CHAINS, progress=False) == one
    assert sum(e.resets for e in ENV_LOG) == 0


def test_shard_from_the_launchers():
    assert Shard.from_env({}) == Shard(0, 1, 0)
    assert Shard.from_env({"RANK": "3", "WORLD_SIZE": "4", "LOCAL_RANK": "1"}) == Shard(3, 4, 1)
    assert Shard.resolve("2/5", {"LOCAL_RANK": "0"}) == Shard(2, 5, 0)
    assert Shard.resolve(None, {"RANK": "1", "WORLD_SIZE": "2"}) == Shard(1, 2, 1)
    for bad in ("2", "2/2", "-1/3", "a/b"):
        with pytest.raises(ValueError, match="shard"):
            Shard.parse(bad, {})
    with pytest.raises(ValueError, match="WORLD_SIZE"):
        Shard.from_env({"WORLD_SIZE": "two"})
    assert Shard(1, 3).take(list(range(8))) == [1, 4, 7]
    assert rank_device("cpu", Shard(1, 2, 1)) == "cpu" and rank_device("cuda:0", Shard(1, 2, 1)) == "cuda:0"


def test_each_rank_takes_its_own_gpu(monkeypatch, tmp_path):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    assert [rank_device("cuda", Shard(r, 6, r % 3)) for r in range(6)] == \
        ["cuda:0", "cuda:1", "cuda:0", "cuda:0", "cuda:1", "cuda:0"]        # LOCAL_RANK modulo the host's GPUs
    assert rank_device("cuda", Shard(0, 1)) == "cuda"                        # one process: as given
    devices = []

    def recording_policy(cfg, env):
        devices.append(cfg.device)
        return SeededPolicy()

    evaluate(_cfg(device="cuda"), tmp_path, counting_env, recording_policy, chains=CHAINS, progress=False,
             shard=Shard(1, 2, local_rank=1))
    assert devices == ["cuda:1"]                                             # what the rank's policy is built on
    assert EvalConfig.load(tmp_path / "eval_config.json").device == "cuda"   # the run's settings stay as given


def _eval_cli(out: Path, *extra: str) -> list[str]:
    # --threads fixed: the default choice counts the free cores, which differ between two ranks and one process
    return ["eval", "--policy", "noop", "--chains", "4", "--max-steps", "2", "--static-size", "32x32",
            "--gripper-size", "16x16", "--no-progress", "--threads", "1", "--out", str(out), *extra]


def test_cli_under_torchrun_and_merge(tmp_path, capsys):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    env.pop("RANK", None), env.pop("WORLD_SIZE", None)
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                           "-m", "robobert.cli", *_eval_cli(tmp_path / "two")],
                          env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert proc.stdout.count("Avg. Len.") == 1 and "its chains are done" in proc.stdout  # one rank merged
    assert sorted(p.name for p in (tmp_path / "two" / PARTS_DIR).glob("*.jsonl")) == \
        ["rank-0-of-2.jsonl", "rank-1-of-2.jsonl"]
    assert main(_eval_cli(tmp_path / "one")) == 0
    assert _doc(tmp_path / "two") == _doc(tmp_path / "one")
    capsys.readouterr()
    assert main(["eval", "--merge", str(tmp_path / "two")]) == 0
    assert "| 4 |" in capsys.readouterr().out
    # a rank's part lost: the merge names the rank to run again, exit code 2
    (tmp_path / "two" / PARTS_DIR / "rank-1-of-2.jsonl").unlink()
    assert main(["eval", "--merge", str(tmp_path / "two")]) == 2
    assert "re-run rank(s) 1 of 2" in capsys.readouterr().err
    assert main(["eval", "--merge", str(tmp_path / "nothing")]) == 2
    assert main(_eval_cli(tmp_path / "bad", "--shard", "2/2")) == 2


def test_calvin_env_chains_split_over_ranks_and_merge(tmp_path):
    """``--env calvin``: CALVIN's chain list is split and merged like the play table's (the simulator
    itself is replaced by the counting env; building it needs calvin_env)."""
    cfg = EvalConfig(env="calvin", calvin_dataset=str(tmp_path / "split"), policy="noop", chains=4, seed=5, max_steps=10)
    one = evaluate(cfg, tmp_path / "one", counting_env, seeded_policy, progress=False)
    assert evaluate(cfg, tmp_path / "two", counting_env, seeded_policy, progress=False, shard=Shard(0, 2)) is None
    two = evaluate(cfg, tmp_path / "two", counting_env, seeded_policy, progress=False, shard=Shard(1, 2))
    assert two == one and _doc(tmp_path / "two") == _doc(tmp_path / "one")
    assert merge(tmp_path / "two") == one                              # the chain list from eval_config.json
