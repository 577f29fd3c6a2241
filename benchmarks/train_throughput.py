"""Training throughput: samples per second and the share of step time spent waiting for data.

Runs the real trainer (``robobert.train.train``, recipe ``stage1``: augmentation, language
encoding, mixup, diffusion loss, AdamW, EMA) on a synthetic store with CALVIN's image sizes
(200x200 static, 84x84 gripper), several times, and prints the median. The first step of every run
(warm-up) is not timed; checkpoint writing and validation are outside the timed step loop.

    python benchmarks/train_throughput.py                      # tiny preset on this CPU
    python benchmarks/train_throughput.py --preset paper       # paper preset (bf16 autocast on CUDA)

With CUDA present and no --preset, both the tiny preset and the paper preset (bf16) are measured.
The paper preset is built with random weights (a BERT-base-sized random BERT and a random ViT-B/32,
saved locally and loaded through ``from_pretrained``), since no weights are downloaded; the speed
does not depend on the values.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
from pathlib import Path

import torch


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return (f"{platform.system()} {cpu}, {os.cpu_count()} CPUs (torch threads {torch.get_num_threads()}), {gpu}; "
            f"torch {torch.__version__}; load average {load:.1f} (the machine may be shared)")


def make_store(folder: Path, episodes: int, frames: int) -> Path:
    from robobert.data import SyntheticSpec, convert, make_calvin_dataset

    src = make_calvin_dataset(folder / "calvin", SyntheticSpec(n_episodes=episodes, frames_per_episode=frames,
                                                               window=64, stride=16, full_keys=False))
    convert(src, folder / "store", progress=False)
    return folder / "store"


def policy_config(preset: str, folder: Path):
    from robobert.policy import make_preset

    cfg = make_preset(preset)
    if preset == "paper":
        from robobert.policy.testing import make_tiny_bert

        from transformers import CLIPVisionConfig, CLIPVisionModel

        bert = make_tiny_bert(folder / "bert-base-random", hidden_size=768, layers=12, heads=12)
        vit = folder / "vit-b32-random"
        CLIPVisionModel(CLIPVisionConfig()).save_pretrained(vit)     # ViT-B/32 at 224, random weights
        cfg = cfg.replace(text=cfg.text.replace(encoder=str(bert)), vision=cfg.vision.replace(model=str(vit)))
    return cfg


def run_once(store: Path, policy_cfg, out: Path, args, precision: str) -> tuple[float, float]:
    from robobert.data import DataConfig
    from robobert.train import RunConfig, StageConfig, TrainConfig, align_data_with_policy, train

    tc = TrainConfig(steps=args.steps, batch_size=args.batch_size, warmup_steps=1, checkpoint_every=10**6,
                     val_batches=0, log_every=max(1, args.steps), tensorboard=False, precision=precision,
                     num_workers=args.num_workers, seed=0)
    cfg = align_data_with_policy(RunConfig(out=str(out), recipe="stage1", policy=policy_cfg,
                                           data=DataConfig(path=str(store), val_fraction=0.0),
                                           stage1=StageConfig(freeze="stage1", language="standard", train=tc)))
    result = train(cfg, progress=False)
    stage = result.stages[0]
    return stage.samples_per_s, stage.data_wait_share


def breakdown(store: Path, policy_cfg, args, repeats: int = 3) -> str:
    """Median seconds per phase of one training step on one batch: where the step time goes."""
    import time

    from torch.utils.data import DataLoader

    from robobert.data import DataConfig, build_datasets
    from robobert.policy import RoboBERTPolicy
    from robobert.train import EMA, EMAConfig, TrainConfig
    from robobert.train.batches import to_device
    from robobert.train.optim import build_optimizer
    from robobert.train.trainer import make_augmenter

    dev = torch.device("cuda" if torch.cuda.is_available() and not args.cpu else "cpu")
    data = DataConfig(path=str(store), val_fraction=0.0, cameras=policy_cfg.cameras,
                      n_obs_steps=policy_cfg.n_obs_steps, horizon=policy_cfg.horizon,
                      use_proprio=policy_cfg.proprio_dim > 0)
    ds, _ = build_datasets(data)
    policy = RoboBERTPolicy(policy_cfg)
    policy.set_action_stats(ds.action_stats)
    policy.apply_freezing("stage1")
    policy.to(dev).train()
    tc = TrainConfig(batch_size=args.batch_size)
    opt = build_optimizer(policy.parameter_groups(tc), tc)
    ema = EMA(policy, EMAConfig())
    augmenter, gen = make_augmenter(data.augment, dev, 0)
    loader = iter(DataLoader(ds, batch_size=args.batch_size, shuffle=True))
    phases: dict[str, list[float]] = {k: [] for k in ("load", "augment", "language+mixup", "loss fwd+bwd",
                                                      "optimizer+ema")}

    def tick(name, t0):
        if dev.type == "cuda":
            torch.cuda.synchronize()
        phases[name].append(time.perf_counter() - t0)
        return time.perf_counter()

    for _ in range(repeats + 1):
        t = time.perf_counter()
        batch = to_device(next(loader), dev)
        t = tick("load", t)
        batch = augmenter.images(batch, gen)
        t = tick("augment", t)
        batch["lang_emb"], batch["lang_mask"] = policy.encode_instructions(list(batch["instruction"]))
        batch = augmenter.mixup(batch, gen)
        t = tick("language+mixup", t)
        loss, _ = policy.loss(batch)
        loss.backward()
        t = tick("loss fwd+bwd", t)
        opt.step()
        opt.zero_grad(set_to_none=True)
        ema.update(policy)
        tick("optimizer+ema", t)
    return ", ".join(f"{k} {statistics.median(v[1:]) * 1000:.0f} ms" for k, v in phases.items())


def measure(preset: str, precision: str, store: Path, work: Path, args) -> None:
    cfg = policy_config(preset, work)
    rates, waits = [], []
    for r in range(args.repeats):
        rate, wait = run_once(store, cfg, work / f"run_{preset}_{r}", args, precision)
        rates.append(rate)
        waits.append(wait)
        print(f"  {preset} run {r + 1}/{args.repeats}: {rate:.1f} samples/s, data wait {wait:.1%}", flush=True)
    dev = "cuda" if torch.cuda.is_available() and not args.cpu else "cpu"
    print(f"{preset} preset, {dev}, precision {precision}, batch {args.batch_size}, {args.steps} steps x "
          f"{args.repeats} runs, num_workers {args.num_workers}: median {statistics.median(rates):.1f} samples/s "
          f"(min {min(rates):.1f}, max {max(rates):.1f}); median data-wait share {statistics.median(waits):.1%}")
    if not args.no_breakdown:
        print(f"  {preset} step breakdown (fp32, batch {args.batch_size}, median of 3): "
              f"{breakdown(store, cfg, args)}", flush=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", choices=["tiny", "paper"], help="default: tiny, plus paper when CUDA is present")
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--num-workers", type=int, default=0)
    p.add_argument("--precision", choices=["auto", "fp32", "bf16"], default="auto")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    p.add_argument("--cpu", action="store_true", help="ignore a GPU")
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--frames", type=int, default=160)
    p.add_argument("--no-breakdown", action="store_true", help="skip the per-phase timing of one step")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.cpu:
        os.environ["CUDA_VISIBLE_DEVICES"] = ""
    print(machine(), flush=True)
    with tempfile.TemporaryDirectory(prefix="robobert-bench-") as tmp:
        work = Path(tmp)
        store = make_store(work, args.episodes, args.frames)
        presets = [args.preset] if args.preset else (["tiny", "paper"] if torch.cuda.is_available() else ["tiny"])
        for preset in presets:
            precision = args.precision
            if preset == "paper" and precision == "auto" and torch.cuda.is_available():
                precision = "bf16"
            measure(preset, precision, store, work, args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
