"""How fast this machine trains: the wall time of one optimizer step of a preset on a synthetic batch.

The quickstart turns a time budget into work with rates measured once on a reference machine; a laptop
that is busier or slower than that machine would overrun the budget (the same step took 0.44 s and 0.80 s
on one 2-core host within a day). :func:`measure_step_seconds` times the step the training will run
(forward, backward and AdamW of the ``tiny`` preset at batch 32, the stage-1 freezing, with the thread
count the trainer chooses), so the plan can scale its rates by what it finds. It does not read data or
augment: those are part of the rates it scales.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Mapping, Sequence

import numpy as np
import torch

from robobert.policy import RoboBERTPolicy, make_preset
from robobert.runtime.threads import apply, choose_threads
from robobert.train.config import STAGE_FREEZING


def synthetic_batch(policy: RoboBERTPolicy, batch_size: int, image_sizes: Mapping[str, tuple[int, int]],
                    seed: int = 0) -> dict:
    """A training batch of random frames ``{cam: (B, To, H, W, 3)}`` uint8, actions ``(B, T, A)`` in [-1, 1] and
    one sentence per sample, for ``policy``'s cameras at ``image_sizes[cam]`` (H, W)."""
    cfg = policy.config
    rng = np.random.default_rng(seed)
    images = {cam: torch.from_numpy(rng.integers(0, 256, (batch_size, cfg.n_obs_steps, *image_sizes[cam], 3),
                                                 dtype=np.uint8)) for cam in cfg.cameras}
    actions = torch.from_numpy(rng.uniform(-1, 1, (batch_size, cfg.horizon, cfg.action_dim)).astype(np.float32))
    words = ["open the drawer", "push the red block to the left", "turn on the led", "lift the blue block"]
    return {"images": images, "actions": actions, "instruction": [words[i % len(words)] for i in range(batch_size)]}


def step_times(steps: int, preset: str = "tiny", batch_size: int = 32,
               image_sizes: Mapping[str, tuple[int, int]] | None = None, threads: int | None = None,
               policy: RoboBERTPolicy | None = None) -> list[float]:
    """Wall seconds of each of ``steps`` optimizer steps (loss, backward, AdamW) of ``preset`` (or of ``policy``)
    on a synthetic batch, in order; stage-1 freezing, fp32, on the CPU, with ``threads`` torch threads (None: as
    the trainer chooses them, :func:`robobert.runtime.threads.choose_threads`), restored afterwards.

    ``image_sizes`` ``{cam: (H, W)}``: the frames as the store holds them (default: 96 x 96 static, 84 x 84
    gripper, what the quickstart records)."""
    if batch_size < 1 or steps < 1:
        raise ValueError(f"batch_size and steps must be >= 1, got {batch_size} and {steps}")
    previous = torch.get_num_threads()
    apply(choose_threads(threads))
    try:
        if policy is None:
            policy = RoboBERTPolicy(make_preset(preset))
            policy.freeze(STAGE_FREEZING["stage1"])
            cfg = policy.config
            policy.set_action_stats({"min": -np.ones(cfg.action_dim), "max": np.ones(cfg.action_dim)})
        sizes = dict(image_sizes or {"rgb_static": (96, 96), "rgb_gripper": (84, 84)})
        missing = [c for c in policy.config.cameras if c not in sizes]
        if missing:
            raise ValueError(f"image_sizes names no size for the policy's cameras {missing}")
        batch = synthetic_batch(policy, batch_size, sizes)
        policy.train()
        opt = torch.optim.AdamW(policy.trainable_parameters(), lr=1e-4)
        times = []
        for _ in range(steps):
            t0 = time.perf_counter()
            loss, _ = policy.loss(batch)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            times.append(time.perf_counter() - t0)
        return times
    finally:
        torch.set_num_threads(previous)


def measure_step_seconds(preset: str = "tiny", batch_size: int = 32,
                         image_sizes: Mapping[str, tuple[int, int]] | None = None, repeats: int = 5,
                         threads: int | None = None, policy: RoboBERTPolicy | None = None,
                         warmup: int = 3) -> float:
    """Median wall seconds of one optimizer step of :func:`step_times`, over ``repeats`` steps after ``warmup``
    untimed ones.

    A fresh process's first steps are slower than the training's (allocator and oneDNN caches): in 10 fresh
    processes (``benchmarks/step_reading.py``) the first step took 1.84 times the steady step and the second
    1.13 times (medians); one untimed step and the median of three read up to 1.37 times the steady step,
    three untimed and the median of five up to 1.18 times, with the same median (0.997 of the old reading)."""
    if batch_size < 1 or repeats < 1 or warmup < 1:
        raise ValueError(f"batch_size, repeats and warmup must be >= 1, got {batch_size}, {repeats} and {warmup}")
    times = step_times(warmup + repeats, preset=preset, batch_size=batch_size, image_sizes=image_sizes,
                       threads=threads, policy=policy)
    return step_reading(times, warmup, repeats)


def step_reading(times: Sequence[float], warmup: int, repeats: int) -> float:
    """The reading of :func:`measure_step_seconds` from a sequence of step times: the median of the ``repeats``
    steps after the first ``warmup`` (those allocate and build caches)."""
    if len(times) < warmup + repeats:
        raise ValueError(f"{len(times)} step times cannot give a reading of {repeats} after {warmup} untimed")
    return statistics.median(times[warmup:warmup + repeats])
