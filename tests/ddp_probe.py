"""Train a run under a launcher (``accelerate launch --cpu --num_processes 2 tests/ddp_probe.py ...``)
and record, per rank, what DDP must guarantee (read by tests/test_train_ddp.py):

    RECORD/batches_rank<r>.jsonl   every batch of dataset indices the rank's sampler handed out
    RECORD/writes_rank<r>.jsonl    every safetensors file the rank wrote, and whether it logged metrics
    RECORD/params_rank<r>.jsonl    after every optimizer step, a float64 sum of the rank's parameters

    python tests/ddp_probe.py CONFIG RECORD [--stop-after N] [--resume]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
from collections.abc import Iterator
from pathlib import Path


def _append(path: Path, record: dict) -> None:
    with path.open("a") as f:
        f.write(json.dumps(record) + "\n")


@contextlib.contextmanager
def recording(record: Path, rank: int) -> Iterator[None]:
    """Record batches, writes and parameter sums of this process (rank ``rank``) into ``record``."""
    from robobert.train import checkpoint, ema, logging, sampler

    record.mkdir(parents=True, exist_ok=True)
    originals = (sampler.EpochBatchSampler.__iter__, checkpoint.save_file, logging.MetricsLogger.log, ema.EMA.update)
    iterate, save_file, log, update = originals

    def recorded_batches(self):
        for b, indices in enumerate(iterate(self), start=self.start_batch):
            _append(record / f"batches_rank{self.rank}.jsonl", {"epoch": self.epoch, "batch": b, "indices": indices})
            yield indices

    def recorded_save(tensors, filename, *a, **kw):
        _append(record / f"writes_rank{rank}.jsonl", {"file": Path(filename).name})
        return save_file(tensors, filename, *a, **kw)

    def recorded_log(self, step, metrics):
        if self.enabled:
            _append(record / f"writes_rank{rank}.jsonl", {"metrics": step})
        return log(self, step, metrics)

    def recorded_update(self, model):
        total = sum(float(p.detach().double().sum()) for p in model.parameters())
        _append(record / f"params_rank{rank}.jsonl", {"sum": total})
        return update(self, model)

    sampler.EpochBatchSampler.__iter__ = recorded_batches
    checkpoint.save_file = recorded_save
    logging.MetricsLogger.log = recorded_log
    ema.EMA.update = recorded_update
    try:
        yield
    finally:
        (sampler.EpochBatchSampler.__iter__, checkpoint.save_file, logging.MetricsLogger.log,
         ema.EMA.update) = originals


def main() -> int:
    import torch

    from robobert.train.config import RunConfig
    from robobert.train.recipe import train

    parser = argparse.ArgumentParser()
    parser.add_argument("config")
    parser.add_argument("record")
    parser.add_argument("--stop-after", type=int)
    parser.add_argument("--resume", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(1)
    with recording(Path(args.record), int(os.environ.get("RANK", "0"))):
        result = train(RunConfig.load(args.config), resume=args.resume, stop_after=args.stop_after, progress=False,
                       cpu=True)
    return 0 if result.completed or args.stop_after else 1


if __name__ == "__main__":
    raise SystemExit(main())
