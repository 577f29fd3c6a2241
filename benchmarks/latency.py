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


def _frame(rng, cams):
    sizes = {"rgb_static": 200, "rgb_gripper": 84}
    return {"images": {c: rng.integers(0, 256, (sizes.get(c, 128),) * 2 + (3,), dtype=np.uint8) for c in cams}}


def bench_preset(name: str, runs: int) -> dict[str, float]:
    """Median seconds per item; the items are measured round-robin, so load bursts from other
    processes hit all of them alike."""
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
    policy.encode_instructions([SENTENCE])
    emb, mask = policy.encode_instructions([SENTENCE])
    with torch.no_grad():
        queries, qmask = policy.connector(emb, mask)
    film = policy.vision_film(queries, qmask)  # the instruction vector of a FiLM encoder, else None
    frame_film = None if film is None else film.repeat_interleave(to, dim=0)
    tokens = policy.encode_images(window, film)
    cond = policy.condition(tokens, emb, mask)
    shape = (1, cfg.horizon, cfg.action_dim)

    def text_uncached():
        enc.clear_cache()
        policy.encode_instructions([SENTENCE])

    def recompute():
        enc.clear_cache()
        policy.predict_chunk(window, SENTENCE)

    def official():  # fp32 everywhere, FiLM map of the whole condition at every denoising step
        enc.clear_cache()
        e, m = policy.encode_instructions([SENTENCE])
        pix = {c: policy.preprocess(w.reshape(-1, *w.shape[2:]), cfg.vision.size_for(c)) for c, w in window.items()}
        toks = {c: policy.vision(p, frame_film).reshape(1, to, -1, policy.vision.dim) for c, p in pix.items()}
        cnd = policy.condition(toks, e, m)
        policy.diffusion.sample(lambda x, t: policy.head(x, t, cnd), shape, cnd.device, None)

    items = {
        "text (BERT, uncached)": text_uncached,
        "text (cache look-up)": lambda: policy.encode_instructions([SENTENCE]),
        "vision, one frame (all cameras)": lambda: policy.encode_images(one, film),
        "connector + fusion": lambda: policy.condition(tokens, emb, mask),
        f"head ({cfg.diffusion.inference_steps} {cfg.diffusion.scheduler} steps)": lambda: policy._sample(cond, None),
        "recompute (everything)": recompute,
        "recompute, official style (fp32, no reuse)": official,
    }
    times: dict[str, list[float]] = {k: [] for k in items}
    times.update({"replan (cached), act() that plans": [], "act (no plan)": [], "act, mean over a rollout": []})
    session = policy.new_session(seed=0)
    for _ in range(cfg.n_action_steps):  # warm-up cycle (its plan encodes the instruction)
        policy.act(_frame(rng, cfg.cameras), SENTENCE, session)
    with torch.no_grad():
        for fn in items.values():
            fn()  # warm-up
    for _ in range(runs):
        with torch.no_grad():
            for key, fn in items.items():
                t0 = time.perf_counter()
                fn()
                times[key].append(time.perf_counter() - t0)
        cycle = []
        for _ in range(cfg.n_action_steps):  # one receding-horizon cycle: one plan, Ta-1 queue pops
            frame = _frame(rng, cfg.cameras)
            plans = session.plans
            t0 = time.perf_counter()
            policy.act(frame, SENTENCE, session)
            dt = time.perf_counter() - t0
            cycle.append(dt)
            times["replan (cached), act() that plans" if session.plans > plans else "act (no plan)"].append(dt)
        times["act, mean over a rollout"].append(statistics.fmean(cycle))
    return {k: statistics.median(v) for k, v in times.items()}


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
