"""Training throughput: samples per second and the share of step time spent waiting for data.

Runs the real trainer (``robobert.train.train``, recipe ``stage1``: augmentation, language
encoding, mixup, diffusion loss, AdamW, EMA) on a synthetic store with CALVIN's image sizes
(200x200 static, 84x84 gripper), several times, and prints the median. The first step of every run
(warm-up) is not timed; checkpoint writing and validation are outside the timed step loop.

    python benchmarks/train_throughput.py                      # tiny preset on this CPU
    python benchmarks/train_throughput.py --preset paper       # paper preset (bf16 autocast on CUDA)
    python benchmarks/train_throughput.py --compare ec0da5c    # this tree against an earlier revision
    python benchmarks/train_throughput.py --compare ec0da5c --competitor   # ... beside a busy process too
    python benchmarks/train_throughput.py --compare f10e7e9 --static-size 96 --obs-steps 1   # the quickstart's sizes
    python benchmarks/train_throughput.py --static-size 96 --obs-steps 1 --diffusion-samples 2   # two noise draws

``--compare REV`` checks REV out into a temporary git worktree and runs every training in a fresh
process, alternating REV and this tree (``--repeats`` rounds), on one synthetic store; each process
trains as that revision's ``robobert train`` does (its own thread choice), then validates on
held-out episodes, so the held-out action error after the same number of samples is printed beside
the speed (one training seed per round: the spread over rounds is the seed spread). With
``--competitor`` every run is repeated with a CPU-bound process as large as the machine (one
spinning torch thread per core, stopped when the run ends and after at most 20 minutes) started
beside it; the slowdown is the idle median over the busy one. The worktree is removed at the end.

With CUDA present and no --preset, both the tiny preset and the paper preset (bf16) are measured.
The paper preset is built with random weights (a BERT-base-sized random BERT and a random ViT-B/32,
saved locally and loaded through ``from_pretrained``), since no weights are downloaded; the speed
does not depend on the values.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _machine import machine_line  # noqa: E402


def make_store(folder: Path, episodes: int, frames: int, static_size: int = 200, gripper_size: int = 84) -> Path:
    from robobert.data import SyntheticSpec, convert, make_calvin_dataset

    src = make_calvin_dataset(folder / "calvin", SyntheticSpec(n_episodes=episodes, frames_per_episode=frames,
                                                               window=64, stride=16, full_keys=False,
                                                               static_size=static_size, gripper_size=gripper_size))
    convert(src, folder / "store", progress=False)
    return folder / "store"


def policy_config(preset: str, folder: Path, obs_steps: int | None = None):
    from robobert.policy import make_preset

    cfg = make_preset(preset)
    if obs_steps is not None:
        cfg = cfg.replace(n_obs_steps=obs_steps)
    if preset == "paper":
        from robobert.policy.testing import make_tiny_bert

        from transformers import CLIPVisionConfig, CLIPVisionModel

        bert = make_tiny_bert(folder / "bert-base-random", hidden_size=768, layers=12, heads=12)
        vit = folder / "vit-b32-random"
        CLIPVisionModel(CLIPVisionConfig()).save_pretrained(vit)     # ViT-B/32 at 224, random weights
        cfg = cfg.replace(text=cfg.text.replace(encoder=str(bert)), vision=cfg.vision.replace(model=str(vit)))
    return cfg


def run_once(store: Path, policy_cfg, out: Path, args, precision: str, seed: int = 0,
             val_fraction: float = 0.0) -> tuple[float, float, dict[str, float]]:
    """One stage-1 training: (samples/s, data-wait share, final validation metrics)."""
    from robobert.data import DataConfig
    from robobert.train import RunConfig, StageConfig, TrainConfig, align_data_with_policy, train

    tc = TrainConfig(steps=args.steps, batch_size=args.batch_size, warmup_steps=1, checkpoint_every=10**6,
                     val_batches=args.val_batches if val_fraction else 0, val_every=0,
                     log_every=max(1, args.steps), tensorboard=False, precision=precision,
                     num_workers=args.num_workers, seed=seed,
                     **({"diffusion_samples": args.diffusion_samples} if args.diffusion_samples != 1 else {}))
    cfg = align_data_with_policy(RunConfig(out=str(out), recipe="stage1", policy=policy_cfg,
                                           data=DataConfig(path=str(store), val_fraction=val_fraction),
                                           stage1=StageConfig(freeze="stage1", language="standard", train=tc)))
    result = train(cfg, progress=False)
    stage = result.stages[0]
    return stage.samples_per_s, stage.data_wait_share, dict(stage.metrics)


def measure(preset: str, precision: str, store: Path, work: Path, args) -> None:
    import torch

    cfg = policy_config(preset, work, args.obs_steps)
    rates, waits = [], []
    for r in range(args.repeats):
        rate, wait, _ = run_once(store, cfg, work / f"run_{preset}_{r}", args, precision)
        rates.append(rate)
        waits.append(wait)
        print(f"  {preset} run {r + 1}/{args.repeats}: {rate:.1f} samples/s, data wait {wait:.1%}", flush=True)
    dev = "cuda" if torch.cuda.is_available() and not args.cpu else "cpu"
    print(f"{preset} preset, {dev}, precision {precision}, batch {args.batch_size}, {args.steps} steps x "
          f"{args.repeats} runs, num_workers {args.num_workers}: median {statistics.median(rates):.1f} samples/s "
          f"(min {min(rates):.1f}, max {max(rates):.1f}); median data-wait share {statistics.median(waits):.1%}")


# ------------------------------------------------------------------------------------- --compare

COMPETITOR = """
import os, sys, time
import torch
deadline = time.time() + float(sys.argv[1])
a = torch.randn(512, 512)
while time.time() < deadline:
    for _ in range(20):
        a = torch.tanh(a @ a * 1e-3)
"""


def _worker(args) -> int:
    """One training in this process with whatever ``robobert`` is importable; one JSON line on stdout."""
    import torch

    t0 = time.perf_counter()
    policy_cfg = policy_config("tiny", Path(args.work), args.obs_steps)
    rate, wait, metrics = run_once(Path(args.store), policy_cfg, Path(args.work) / "run",
                                   args, "fp32", seed=args.seed, val_fraction=args.val_fraction)
    threads = torch.get_num_threads()
    print("RESULT " + json.dumps({"samples_per_s": rate, "data_wait": wait, "threads": threads,
                                  "action_mse": metrics.get("val/action_mse", float("nan")),
                                  "wall_s": time.perf_counter() - t0}), flush=True)
    return 0


def _run_tree(src: Path, args, store: Path, work: Path, seed: int, competitor: bool) -> dict:
    """A fresh process training with the ``robobert`` of ``src`` (beside a competitor when asked)."""
    env = dict(os.environ, PYTHONPATH=str(src))
    for key in ("OMP_WAIT_POLICY", "KMP_BLOCKTIME", "OMP_NUM_THREADS"):
        env.pop(key, None)  # each revision chooses as it would by itself
    rival = None
    if competitor:
        rival = subprocess.Popen([sys.executable, "-c", COMPETITOR, "1200"], env=dict(env, PYTHONPATH=""),
                                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(2.0)  # the competitor is up and busy before training starts
    cmd = [sys.executable, str(Path(__file__).resolve()), "--_worker", "--store", str(store), "--work", str(work),
           "--seed", str(seed), "--steps", str(args.steps), "--batch-size", str(args.batch_size),
           "--num-workers", str(args.num_workers), "--val-fraction", str(args.val_fraction),
           "--val-batches", str(args.val_batches)]
    if args.obs_steps is not None:
        cmd += ["--obs-steps", str(args.obs_steps)]
    if args.diffusion_samples != 1:
        cmd += ["--diffusion-samples", str(args.diffusion_samples)]
    try:
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=3600)
    finally:
        if rival is not None:
            rival.terminate()
            rival.wait(timeout=30)
        shutil.rmtree(work, ignore_errors=True)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    if proc.returncode != 0 or not lines:
        raise SystemExit(f"training with {src} failed (exit {proc.returncode}):\n{proc.stderr[-3000:]}")
    return json.loads(lines[-1][len("RESULT "):])


def _summary(rows: list[dict], key: str) -> str:
    values = [r[key] for r in rows]
    return f"{statistics.median(values):.4g} (min {min(values):.4g}, max {max(values):.4g})"


def compare(args) -> int:
    rev = args.compare
    sha = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", rev], capture_output=True, text=True)
    if sha.returncode != 0:
        print(f"error: {rev!r} is not a revision of {ROOT}", file=sys.stderr)
        return 2
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                          text=True).stdout.strip()
    dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"],
                           capture_output=True, text=True).stdout.strip()
    with tempfile.TemporaryDirectory(prefix="robobert-compare-") as tmp:
        work = Path(tmp)
        tree = work / f"rev-{sha.stdout.strip()}"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(tree), rev], check=True,
                       capture_output=True)
        try:
            store = make_store(work, args.episodes, args.frames, args.static_size, args.gripper_size)
            trees = {f"{sha.stdout.strip()} (before)": tree / "src",
                     f"{head}{'+changes' if dirty else ''} (this tree)": ROOT / "src"}
            loads = ["idle", "competitor"] if args.competitor else ["idle"]
            rows: dict[tuple[str, str], list[dict]] = {(t, ld): [] for t in trees for ld in loads}
            for r in range(args.repeats):
                for ld in loads:
                    for name, src in trees.items():
                        if ld == "competitor" and args.competitor_trees == "this" and src != ROOT / "src":
                            continue
                        res = _run_tree(src, args, store, work / "run", seed=r, competitor=ld == "competitor")
                        rows[(name, ld)].append(res)
                        print(f"  round {r + 1}/{args.repeats} {ld:10s} {name}: {res['samples_per_s']:.1f} samples/s, "
                              f"{res['threads']} thread(s), held-out action MSE {res['action_mse']:.4f}, "
                              f"load {os.getloadavg()[0]:.1f}", flush=True)
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tree)], capture_output=True)
            subprocess.run(["git", "-C", str(ROOT), "worktree", "prune"], capture_output=True)
    old, new = list(trees)
    to = "" if args.obs_steps is None else f", To {args.obs_steps}"
    print(f"\ntiny preset{to}, stage 1, batch {args.batch_size}, {args.steps} steps ({args.steps * args.batch_size} "
          f"samples) per run, cameras {args.static_size}/{args.gripper_size} px stored, num_workers "
          f"{args.num_workers}, {args.repeats} rounds (seeds 0..{args.repeats - 1}), alternating:")
    print("| revision | load | samples/s, median (min, max) | held-out action MSE, median (min, max) |")
    print("|---|---|---:|---:|")
    rows = {k: v for k, v in rows.items() if v}
    for (name, ld), rs in rows.items():
        print(f"| {name} | {ld} | {_summary(rs, 'samples_per_s')} | {_summary(rs, 'action_mse')} |")
    med = {k: statistics.median(r["samples_per_s"] for r in v) for k, v in rows.items()}
    for ld in loads:
        if (old, ld) in med:
            print(f"speed-up, {ld}: {med[(new, ld)] / med[(old, ld)]:.2f}x")
    if args.competitor:
        for name in trees:
            if (name, "competitor") in med:
                print(f"slowdown beside the competitor, {name}: {med[(name, 'idle')] / med[(name, 'competitor')]:.2f}x")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", choices=["tiny", "paper"], help="default: tiny, plus paper when CUDA is present")
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--num-workers", type=int, default=0)
    p.add_argument("--precision", choices=["auto", "fp32", "bf16"], default="auto")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: one per free core)")
    p.add_argument("--cpu", action="store_true", help="ignore a GPU")
    p.add_argument("--obs-steps", type=int, default=None,
                   help="observation frames per sample (To; default: the preset's; the quickstart trains at 1)")
    p.add_argument("--diffusion-samples", type=int, default=1,
                   help="train.diffusion_samples: noisy copies of each action chunk per step (revisions before "
                        "it take only 1)")
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--frames", type=int, default=160)
    p.add_argument("--static-size", type=int, default=200, help="stored static camera size (CALVIN: 200)")
    p.add_argument("--gripper-size", type=int, default=84, help="stored gripper camera size (CALVIN: 84)")
    p.add_argument("--compare", metavar="REV", help="measure an earlier revision beside this tree (see above)")
    p.add_argument("--competitor", action="store_true", help="with --compare: also beside a CPU-bound process")
    p.add_argument("--competitor-trees", choices=["both", "this"], default="both",
                   help="with --competitor: run the competitor beside both revisions or beside this tree only")
    p.add_argument("--val-fraction", type=float, default=0.25, help="with --compare: held-out episodes")
    p.add_argument("--val-batches", type=int, default=4, help="with --compare: held-out batches evaluated")
    p.add_argument("--_worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--store", help=argparse.SUPPRESS)
    p.add_argument("--work", help=argparse.SUPPRESS)
    p.add_argument("--seed", type=int, default=0, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.cpu:
        os.environ["CUDA_VISIBLE_DEVICES"] = ""
    if args._worker:
        return _worker(args)
    if args.compare:
        if args.episodes < 4:
            p.error("--compare needs --episodes >= 4 (a quarter are held out)")
        import torch  # noqa: F401  (after the parse: --help stays fast)

        print(f"machine: {machine_line()}", flush=True)
        return compare(args)
    from robobert.runtime.threads import configure

    configure(args.threads)
    print(f"machine: {machine_line()}", flush=True)
    with tempfile.TemporaryDirectory(prefix="robobert-bench-") as tmp:
        work = Path(tmp)
        store = make_store(work, args.episodes, args.frames, args.static_size, args.gripper_size)
        presets = [args.preset] if args.preset else (["tiny", "paper"] if torch.cuda.is_available() else ["tiny"])
        for preset in presets:
            precision = args.precision
            if preset == "paper" and precision == "auto" and torch.cuda.is_available():
                precision = "bf16"
            measure(preset, precision, store, work, args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
