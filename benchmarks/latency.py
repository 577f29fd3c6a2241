"""Inference latency of the RoboBERT policy: one re-plan and one act() call, per component.

For each preset (``tiny``, ``paper``) this prints the median over ``--runs`` repetitions of:

- each component on its own: BERT on one instruction (uncached) and a cache look-up, the vision encoder
  on one observation frame (all cameras), connector + fusion, and the diffusion head's sampling loop;
- ``recompute``: a re-plan that recomputes everything (BERT, every camera of all To frames, fusion,
  head), with this package's kernels (bf16 ViT copies on CPU where configured, FiLM condition share
  computed once per plan);
- ``recompute, official style``: the same in fp32 with the FiLM map applied to the whole condition
  at every denoising step, which is what the official code does at every re-plan;
- ``replan (cached)``: the act() call that re-plans inside a rollout: the instruction's BERT
  features come from the cache and only the newest frame is encoded (the older one was encoded when it
  arrived), then fusion and head;
- ``act (no plan)``: the other act() calls (pop the queue; encode the frame when the next plan needs it)
  and the mean act() time over a whole rollout.

Weights are random (latency does not depend on their values); the paper preset tokenises with the
MiniLM tokenizer, which is the same uncased WordPiece vocabulary as bert-base-uncased.

    python benchmarks/latency.py                 # both presets
    python benchmarks/latency.py --presets tiny --runs 5
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import numpy as np
import torch

from robobert.policy import RoboBERTPolicy, make_preset
from robobert.policy.configuration import MINILM, TextConfig

SENTENCE = "pull the handle to open the drawer"


def _median_time(fn, runs: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _frame(rng, cams):
    sizes = {"rgb_static": 200, "rgb_gripper": 84}
    return {"images": {c: rng.integers(0, 256, (sizes.get(c, 128),) * 2 + (3,), dtype=np.uint8) for c in cams}}


def bench_preset(name: str, runs: int) -> dict[str, float]:
    cfg = make_preset(name)
    if name == "paper":
        cfg = cfg.replace(text=TextConfig(**{**cfg.text.to_dict(), "tokenizer": MINILM}))
    policy = RoboBERTPolicy(cfg, pretrained=False).eval()
    a = cfg.action_dim
    policy.set_action_stats({"min": -np.ones(a), "max": np.ones(a)})
    rng = np.random.default_rng(0)
    to = cfg.n_obs_steps
    frames = [_frame(rng, cfg.cameras) for _ in range(to)]
    window = {c: torch.from_numpy(np.stack([f["images"][c] for f in frames]))[None] for c in cfg.cameras}
    one = {c: w[:, -1:] for c, w in window.items()}
    enc = policy.text_encoder
    out: dict[str, float] = {}
    with torch.no_grad():
        def text_uncached():
            enc.clear_cache()
            policy.encode_instructions([SENTENCE])

        out["text (BERT, uncached)"] = _median_time(text_uncached, runs)
        policy.encode_instructions([SENTENCE])
        out["text (cache look-up)"] = _median_time(lambda: policy.encode_instructions([SENTENCE]), runs)
        out["vision, one frame (all cameras)"] = _median_time(lambda: policy.encode_images(one), runs)
        tokens = policy.encode_images(window)
        emb, mask = policy.encode_instructions([SENTENCE])
        out["connector + fusion"] = _median_time(lambda: policy.condition(tokens, emb, mask), runs)
        cond = policy.condition(tokens, emb, mask)
        out[f"head ({cfg.diffusion.inference_steps} {cfg.diffusion.scheduler} steps)"] = _median_time(
            lambda: policy._sample(cond, None), runs)

        def recompute():
            enc.clear_cache()
            policy.predict_chunk(window, SENTENCE)

        out["recompute (everything)"] = _median_time(recompute, runs)

        def official():  # fp32 everywhere, FiLM map of the whole condition at every denoising step
            enc.clear_cache()
            e, m = policy.encode_instructions([SENTENCE])
            pix = {c: policy.preprocess(w.reshape(-1, *w.shape[2:]), cfg.vision.size_for(c)) for c, w in window.items()}
            toks = {c: policy.vision(p).reshape(1, to, -1, policy.vision.dim) for c, p in pix.items()}
            cnd = policy.condition(toks, e, m)
            shape = (1, cfg.horizon, cfg.action_dim)
            policy.diffusion.sample(lambda x, t: policy.head(x, t, cnd), shape, cnd.device, None)

        out["recompute, official style (fp32, no reuse)"] = _median_time(official, runs)

    session = policy.new_session(seed=0)
    plan_times, step_times, all_times = [], [], []
    steps = (runs + 1) * cfg.n_action_steps
    for i in range(steps):
        frame = _frame(rng, cfg.cameras)
        plans = session.plans
        t0 = time.perf_counter()
        policy.act(frame, SENTENCE, session)
        dt = time.perf_counter() - t0
        if i < cfg.n_action_steps:
            continue  # the first cycle warms up (and plans with an uncached instruction)
        all_times.append(dt)
        (plan_times if session.plans > plans else step_times).append(dt)
    out["replan (cached), act() that plans"] = statistics.median(plan_times)
    out["act (no plan)"] = statistics.median(step_times)
    out["act, mean over a rollout"] = statistics.fmean(all_times)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=["tiny", "paper"])
    parser.add_argument("--runs", type=int, default=7)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    print(f"machine: {platform.machine()} {platform.processor() or ''} {os.cpu_count()} CPUs, "
          f"torch {torch.__version__}, {torch.get_num_threads()} threads, "
          f"load average before {load[0]:.2f} (other processes share the cores)")
    for name in args.presets:
        res = bench_preset(name, args.runs)
        print(f"\npreset {name} (median of {args.runs} runs, batch 1, precisions as the preset configures)")
        for k, v in res.items():
            print(f"  {k:<40} {v * 1000:9.1f} ms")
        replan = res["replan (cached), act() that plans"]
        print(f"  re-plan speed-up vs recompute with the same kernels: {res['recompute (everything)'] / replan:.2f}x")
        print(f"  re-plan speed-up vs the official-style recompute:    "
              f"{res['recompute, official style (fp32, no reuse)'] / replan:.2f}x")
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    print(f"\nload average after {load[0]:.2f}")


if __name__ == "__main__":
    main()
