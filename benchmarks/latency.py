"""Inference latency of the RoboBERT policy against the authors' eval path, per backend.

For each preset (``tiny``, ``paper``; random weights, no download: the paper preset's BERT and ViT-B/32
are built from their architectures, about 203M parameters without BERT's pooler) this prints medians over
``--runs`` round-robin repetitions (every variant once per repetition, so load bursts from other processes
hit all of them alike):

- ``authors' eval path``: what the official ``GPTAgent.step`` computes per call, modelled with this
  package's modules in fp32 eager torch (``nn.Conv1d`` kernels): the instruction's BERT features cached
  once (their ``val_annotations``), and at every re-plan the language connector, the ViT on both frames
  of each camera (one call per camera), the fusion, and 10 UNet steps that each apply the FiLM map of the
  whole condition; every call preprocesses the newest frame. This model of their code matched the
  authors' own code within 1% (issue 26);
- ``robobert BACKEND``: ``act()`` through each available inference backend (``torch``; ``onnxruntime``
  when installed): a re-plan encodes only the newest frame (the older one was encoded when it arrived),
  reuses the connector output, computes the FiLM condition share once per plan;
- for each: the ``act()`` call that re-plans, the other calls, and the mean per control step over a
  ``Ta``-step cycle (one plan, ``Ta - 1`` queue pops), plus the vision encoder on one frame (all cameras),
  the fusion and the head's sampling loop on their own.

Then the ratios against the authors' path, and the chunk of each variant for one fixed seed and noise
against the fp32 eager reference (``nn.Conv1d`` kernels, no backend), with the tolerance.

    python benchmarks/latency.py                    # both presets
    python benchmarks/latency.py --presets paper --runs 7
"""

from __future__ import annotations

import argparse
import contextlib
import os
import platform
import statistics
import time

import numpy as np
import torch

from robobert.policy import RoboBERTPolicy, make_preset, precision, unet
from robobert.policy.backend import onnxruntime_available, resolve_backend
from robobert.policy.configuration import MINILM, TextConfig
from robobert.policy.precision import cpu_precision, describe_cpu

SENTENCE = "pull the handle to open the drawer"
TOLERANCE = 1e-4  # max |chunk - fp32 reference| (raw actions in [-1, 1]) to call two chunks equal


def _frame(rng, cams):
    sizes = {"rgb_static": 200, "rgb_gripper": 84}
    return {"images": {c: rng.integers(0, 256, (sizes.get(c, 128),) * 2 + (3,), dtype=np.uint8) for c in cams}}


@contextlib.contextmanager
def _conv1d_kernels(fp32: bool = False):
    """The UNet with torch's ``nn.Conv1d`` kernels (what the authors' code runs), not this package's matmuls;
    ``fp32``: and no bf16 copies, whatever the CPU (as if it had no native bf16)."""
    saved, flags = unet.matmul_convolutions, precision.cpu_flags
    unet.matmul_convolutions = lambda x: x.dtype == torch.bfloat16
    if fp32:
        precision.cpu_flags = lambda: frozenset()
    try:
        yield
    finally:
        unet.matmul_convolutions, precision.cpu_flags = saved, flags


class AuthorsPath:
    """The official ``GPTAgent.step`` as computations on this package's modules (see the docstring)."""

    def __init__(self, policy: RoboBERTPolicy):
        self.policy = policy
        cfg = policy.config
        self.emb, self.mask = policy.encode_instructions([SENTENCE])  # cached once, as their val_annotations
        self.pixels: list[dict[str, torch.Tensor]] = []
        self.to = cfg.n_obs_steps

    def step(self, frame, plan: bool, generator=None) -> torch.Tensor | None:
        p, cfg = self.policy, self.policy.config
        pix = {c: p.preprocess(torch.from_numpy(frame["images"][c])[None], cfg.vision.size_for(c)) for c in cfg.cameras}
        self.pixels = (self.pixels or [pix] * self.to)[1:] + [pix]
        if not plan:
            return None
        with _conv1d_kernels():
            queries, qmask = p.connector(self.emb, self.mask)
            film = p.vision_film(queries, qmask)
            tokens = {}
            for c in cfg.cameras:  # one ViT call per camera over both frames
                x = torch.cat([f[c] for f in self.pixels])
                f = None if film is None else film.repeat_interleave(self.to, dim=0)
                tokens[c] = p.vision(x, f).reshape(1, self.to, -1, p.vision.dim)
            cond = p.fuse_eager(tokens, queries, qmask)
            shape = (1, cfg.horizon, cfg.action_dim)
            chunk = p.diffusion.sample(lambda x, t: p.head(x, t, cond), shape, cond.device, generator)
        return p.normalizer.unnormalize(chunk)


def bench_preset(name: str, runs: int) -> None:
    cfg = make_preset(name)
    if name == "paper":
        cfg = cfg.replace(text=TextConfig(**{**cfg.text.to_dict(), "tokenizer": MINILM}))
    policy = RoboBERTPolicy(cfg, pretrained=False).eval()
    a, ta = cfg.action_dim, cfg.n_action_steps
    policy.set_action_stats({"min": -np.ones(a), "max": np.ones(a)})
    n_params = sum(p.numel() for p in policy.parameters())
    n_text = sum(p.numel() for p in policy.text_encoder.parameters())
    rng = np.random.default_rng(0)
    backends = ["torch"] + (["onnxruntime"] if onnxruntime_available() else [])
    auto = resolve_backend("auto", policy)

    frames = [_frame(rng, cfg.cameras) for _ in range(cfg.n_obs_steps)]
    window = {c: torch.from_numpy(np.stack([f["images"][c] for f in frames]))[None] for c in cfg.cameras}
    one = {c: w[:, -1:] for c, w in window.items()}

    # the same chunk for a fixed seed and noise: the fp32 eager reference (torch backend, nn.Conv1d kernels)
    with _conv1d_kernels(fp32=True):
        reference = policy.predict_chunk(window, SENTENCE, generator=torch.Generator().manual_seed(0))
    authors = AuthorsPath(policy)
    with torch.no_grad():
        for f in frames[:-1]:
            authors.step(f, plan=False)
        diffs = {"authors' eval path": authors.step(frames[-1], True, torch.Generator().manual_seed(0))}
    export_s = {}
    for b in backends:
        t0 = time.perf_counter()
        policy.use_backend(b)
        diffs[f"robobert {b}"] = policy.predict_chunk(window, SENTENCE, generator=torch.Generator().manual_seed(0))
        export_s[b] = time.perf_counter() - t0  # the first plan exports the onnxruntime graphs
    diffs = {k: float((v - reference).abs().max()) for k, v in diffs.items()}

    times: dict[str, dict[str, list[float]]] = {}
    sessions = {}
    authors = AuthorsPath(policy)
    for b in backends:  # a warm-up cycle each (its first plan encodes the instruction)
        policy.use_backend(b)
        sessions[b] = policy.new_session(seed=0)
        for _ in range(ta):
            policy.act(_frame(rng, cfg.cameras), SENTENCE, sessions[b])
    with torch.no_grad():
        for i in range(ta):
            authors.step(_frame(rng, cfg.cameras), plan=i == 0)

    def record(variant, key, dt):
        times.setdefault(variant, {}).setdefault(key, []).append(dt)

    for _ in range(runs):
        with torch.no_grad():  # the authors' path, one cycle
            cycle = []
            for i in range(ta):
                frame = _frame(rng, cfg.cameras)
                t0 = time.perf_counter()
                authors.step(frame, plan=i == 0)
                cycle.append(time.perf_counter() - t0)
            record("authors' eval path", "re-plan", cycle[0])
            record("authors' eval path", "act, no plan", statistics.median(cycle[1:]))
            record("authors' eval path", "per control step", statistics.fmean(cycle))
        for b in backends:
            policy.use_backend(b)
            variant, session = f"robobert {b}", sessions[b]
            cycle = []
            for _ in range(ta):
                frame = _frame(rng, cfg.cameras)
                plans = session.plans
                t0 = time.perf_counter()
                policy.act(frame, SENTENCE, session)
                cycle.append(time.perf_counter() - t0)
                if session.plans > plans:
                    record(variant, "re-plan", cycle[-1])
            record(variant, "act, no plan", statistics.median(cycle[1:]))
            record(variant, "per control step", statistics.fmean(cycle))
            with torch.no_grad():
                emb, mask = policy.encode_instructions([SENTENCE])
                queries, qmask = policy.connector(emb, mask)
                film = policy.vision_film(queries, qmask)
                for key, fn in (("vision, one frame", lambda: policy.encode_images(one, film)),
                                ("fusion", lambda: policy.fuse(tokens, queries, qmask)),
                                ("head sampling", lambda: policy._sample(cond, None))):
                    t0 = time.perf_counter()
                    out = fn()
                    record(variant, key, time.perf_counter() - t0)
                    if key == "vision, one frame":
                        tokens = {c: out[c].expand(1, cfg.n_obs_steps, *out[c].shape[2:]) for c in cfg.cameras}
                    elif key == "fusion":
                        cond = out
    med = {v: {k: statistics.median(x) * 1000 for k, x in d.items()} for v, d in times.items()}

    print(f"\npreset {name}: {n_params / 1e6:.0f}M parameters, {(n_params - n_text) / 1e6:.0f}M without the BERT "
          f"(random weights), batch 1, To={cfg.n_obs_steps} "
          f"Ta={ta}, {cfg.diffusion.inference_steps} {cfg.diffusion.scheduler} steps; median of {runs} runs, ms")
    print(f"  precision on this CPU: vision {cpu_precision(cfg.vision.cpu_inference_bf16)}, UNet "
          f"{cpu_precision(cfg.unet.cpu_inference_bf16)} (config asks bf16: vision {cfg.vision.cpu_inference_bf16}, "
          f"UNet {cfg.unet.cpu_inference_bf16}; honoured only with native bf16)")
    for b in backends:
        policy.use_backend(b)
        note = f"; first plan with graph export {export_s[b]:.1f} s" if b != "torch" else ""
        print(f"  backend {b}{' (auto: the one serve and eval use)' if b == auto else ''}: "
              f"{policy.backend_description()}{note}")
    keys = ["re-plan", "act, no plan", "per control step", "vision, one frame", "fusion", "head sampling"]
    print(f"  {'':<24}" + "".join(f"{k:>19}" for k in keys))
    for variant, row in med.items():
        print(f"  {variant:<24}" + "".join(f"{row[k]:>19.1f}" if k in row else f"{'':>19}" for k in keys))
    base = med["authors' eval path"]
    for b in backends:
        row = med[f"robobert {b}"]
        print(f"  robobert {b} vs the authors' path: re-plan {base['re-plan'] / row['re-plan']:.2f}x, "
              f"per control step {base['per control step'] / row['per control step']:.2f}x")
    print(f"  chunk for seed 0 against the fp32 eager reference (tolerance {TOLERANCE:g}): " + ", ".join(
        f"{k} {v:.1e} ({'equal' if v <= TOLERANCE else 'DIFFERENT'})" for k, v in diffs.items()))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=["tiny", "paper"])
    parser.add_argument("--runs", type=int, default=7)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    print(f"machine: {platform.machine()}, {os.cpu_count()} CPUs: {describe_cpu()}")
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; load average before {load[0]:.2f} "
          f"(other processes share the cores)")
    for name in args.presets:
        bench_preset(name, args.runs)
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    print(f"\nload average after {load[0]:.2f}")


if __name__ == "__main__":
    main()
