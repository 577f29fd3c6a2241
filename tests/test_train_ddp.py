"""What DDP must guarantee, checked on real processes: ``accelerate launch --multi_gpu --num_processes 2``
on a machine without a GPU starts two CPU processes (gloo; ``--cpu --num_processes 2`` without a
config file starts ONE process in accelerate 1.x, so it cannot be the launcher here) that train a
micro run with gradient accumulation through tests/ddp_probe.py, which records every rank's
batches, file writes and parameters.

- one process writes the checkpoints and the logs (the other only its own RNG state);
- the ranks' batches are disjoint and together cover the epoch, as one process's at the same
  global batch; after every step the ranks hold the same parameters;
- the loss curve matches a one-process run at the same global batch, within tolerance;
- a two-process run stopped and resumed under two processes continues where it stopped: the same
  batches and the same final parameters as the uninterrupted run.
"""

from __future__ import annotations

import csv
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from ddp_probe import recording
from robobert.train import train
from robobert.train.testing import micro_run_config, micro_setup

PROBE = Path(__file__).with_name("ddp_probe.py")
STEPS, BATCH, ACCUM = 8, 4, 2  # 90 windows: 11 micro-batches of 2 x 4 per epoch, so 8 steps span 1.5 epochs



torch.set_num_threads(1)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _launch(config: Path, record: Path, *extra: str) -> None:
    accelerate = str(Path(sys.executable).parent / "accelerate")  # the launcher of this environment's accelerate
    env = {**os.environ, "OMP_NUM_THREADS": "1", "TOKENIZERS_PARALLELISM": "false", "CUDA_VISIBLE_DEVICES": ""}
    for key in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(key, None)
    proc = subprocess.run([accelerate, "launch", "--multi_gpu", "--num_processes", "2", "--num_machines", "1",
                           "--mixed_precision", "no", "--dynamo_backend", "no", "--main_process_port", str(_free_port()),
                           str(PROBE), str(config), str(record), *extra],
                          env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]


def _lines(path: Path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines()] if path.is_file() else []


def _losses(run: Path) -> list[float]:
    with (run / "stage1" / "metrics.csv").open() as f:
        return [float(r["train/loss"]) for r in csv.DictReader(f) if r.get("train/loss")]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("ddp")
    setup = micro_setup(root / "setup")
    cfg = micro_run_config(setup, root / "two", recipe="stage1", steps=STEPS, batch_size=BATCH, grad_accum=ACCUM,
                           checkpoint_every=4, val_batches=0)
    cfg.save(root / "two.json")
    _launch(root / "two.json", root / "rec-two")
    resumed = cfg.replace(out=str(root / "resumed"))
    resumed.save(root / "resumed.json")
    _launch(root / "resumed.json", root / "rec-resumed", "--stop-after", "3")
    stopped = _lines(root / "rec-resumed" / "batches_rank0.jsonl")
    _launch(root / "resumed.json", root / "rec-resumed", "--resume")
    # one process at the same global batch: twice the per-process batch, the same accumulation
    one = cfg.replace(out=str(root / "one"), stage1=cfg.stage1.replace(train=cfg.stage1.train.replace(batch_size=2 * BATCH)))
    with recording(root / "rec-one", rank=0):
        train(one, progress=False, cpu=True)
    return root, len(stopped)


def test_one_process_writes_checkpoints_and_logs(runs):
    root, _ = runs
    w0, w1 = _lines(root / "rec-two" / "writes_rank0.jsonl"), _lines(root / "rec-two" / "writes_rank1.jsonl")
    assert {r["file"] for r in w1 if "file" in r} == {"rng_rank1.safetensors"}
    assert not [r for r in w1 if "metrics" in r]
    assert {"model.safetensors", "ema.safetensors", "optimizer.safetensors", "rng_rank0.safetensors"} <= \
        {r["file"] for r in w0 if "file" in r}
    assert [r["metrics"] for r in w0 if "metrics" in r] == list(range(1, STEPS + 1))
    assert [s.name for s in sorted((root / "two" / "stage1" / "checkpoints").glob("step_*"))] == \
        ["step_0000004", "step_0000008"]


def test_rank_batches_are_disjoint_cover_the_epoch_and_match_one_process(runs):
    root, _ = runs
    per_rank = [_lines(root / "rec-two" / f"batches_rank{r}.jsonl") for r in range(2)]
    assert len(per_rank[0]) == len(per_rank[1]) == STEPS * ACCUM            # every micro-batch, both ranks
    epoch0 = [[b["indices"] for b in rank if b["epoch"] == 0] for rank in per_rank]
    seen = [i for rank in epoch0 for batch in rank for i in batch]
    assert len(seen) == len(set(seen)) == (90 // (2 * BATCH)) * 2 * BATCH   # disjoint, the whole epoch but its tail
    for b0, b1 in zip(*per_rank):
        assert (b0["epoch"], b0["batch"]) == (b1["epoch"], b1["batch"]) and not set(b0["indices"]) & set(b1["indices"])
    one = [sorted(b["indices"]) for b in _lines(root / "rec-one" / "batches_rank0.jsonl")]
    assert one == [sorted(a["indices"] + b["indices"]) for a, b in zip(*per_rank)]  # the same global batches
    # gradients are synchronised: after every optimizer step both ranks hold the same parameters
    p0, p1 = (_lines(root / "rec-two" / f"params_rank{r}.jsonl") for r in range(2))
    assert len(p0) == STEPS and p0 == p1


def test_loss_curve_matches_one_process_at_the_same_global_batch(runs):
    root, _ = runs
    two, one = _losses(root / "two"), _losses(root / "one")
    assert len(two) == len(one) == STEPS
    mean_two, mean_one = sum(two) / STEPS, sum(one) / STEPS
    assert abs(mean_two - mean_one) < 0.10 * mean_one, (two, one)
    assert abs(two[0] - one[0]) < 0.10 * one[0], (two, one)  # the same weights and samples at step 1


def test_resume_under_two_processes_continues_where_it_stopped(runs):
    root, stopped = runs
    assert stopped == 3 * ACCUM                                            # the stop run read 3 steps' batches
    for r in range(2):
        assert _lines(root / "rec-resumed" / f"batches_rank{r}.jsonl") == _lines(root / "rec-two" / f"batches_rank{r}.jsonl")
    a = root / "two" / "stage1" / "checkpoints" / f"step_{STEPS:07d}" / "state"
    b = root / "resumed" / "stage1" / "checkpoints" / f"step_{STEPS:07d}" / "state"
    for name in ("model.safetensors", "ema.safetensors", "optimizer.safetensors"):
        ta, tb = load_file(str(a / name)), load_file(str(b / name))
        assert ta.keys() == tb.keys()
        for k in ta:
            torch.testing.assert_close(ta[k], tb[k], rtol=0, atol=0, msg=f"{name} {k}")
    assert _losses(root / "resumed") == _losses(root / "two")
