"""Where the time of one training step goes: forward and backward per component, augmentations,
mixup, data wait, optimizer and EMA (median over several steps, wall and CPU milliseconds).

    python benchmarks/train_profile.py                    # tiny at batch 32, CALVIN's 200/84 px cameras
    python benchmarks/train_profile.py --static-size 96   # the quickstart's recording size
    python benchmarks/train_profile.py --threads 1
    python benchmarks/train_profile.py --stored-size      # augment at the stored size (before image_sizes)
    python benchmarks/train_profile.py --static-size 96 --obs-steps 1 --down-dims 32,64,128   # a variant's step
    python benchmarks/train_profile.py --static-size 96 --obs-steps 1 --freeze-blocks 3       # stage 1 with the CNN's leading blocks frozen

The step is cut into segments at component boundaries: each segment's tensor inputs are detached
leaves, so its forward and its backward can be timed alone (the backward runs segment by segment in
reverse order, handing each input's gradient to the segment that produced it: the same gradients as
one backward through the whole graph). The segmented loss is checked against ``policy.loss`` on the
same batch and noise before anything is timed, so the profile cannot drift from the real step.
CPU time (``process_time``, all threads) is printed beside wall time: on a shared machine it is the
steadier figure.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import torch  # noqa: E402

from robobert.config import int_list  # noqa: E402
from robobert.runtime.threads import configure  # noqa: E402

from _machine import machine_line  # noqa: E402
from train_throughput import make_store  # noqa: E402

ORDER = ("data wait", "augmentations", "text (frozen, cached)", "connector", "FiLM", "vision", "keypoints",
         "fusion", "UNet", "diffusion loss", "mixup", "optimizer", "EMA")


class Segments:
    """Forward/backward timings of a chain of functions whose tensor inputs are cut from the graph."""

    def __init__(self) -> None:
        self.fwd: dict[str, float] = defaultdict(float)
        self.bwd: dict[str, float] = defaultdict(float)
        self.cpu_fwd: dict[str, float] = defaultdict(float)
        self.cpu_bwd: dict[str, float] = defaultdict(float)
        self._records: list[tuple[str, list[torch.Tensor], list[torch.Tensor]]] = []
        self._producer: dict[int, torch.Tensor] = {}  # id(leaf) -> the output it was cut from

    def __call__(self, name: str, fn, *args):
        leaves, ins = [], []
        for a in args:
            if torch.is_tensor(a) and a.requires_grad:
                leaf = a.detach().requires_grad_(True)
                self._producer[id(leaf)] = a
                leaves.append(leaf)
                ins.append(leaf)
            else:
                ins.append(a)
        w, c = time.perf_counter(), time.process_time()
        out = fn(*ins)
        self.fwd[name] += time.perf_counter() - w
        self.cpu_fwd[name] += time.process_time() - c
        outs = [o for o in (out if isinstance(out, tuple) else (out,)) if torch.is_tensor(o) and o.requires_grad]
        self._records.append((name, leaves, outs))
        return out

    def backward(self, loss: torch.Tensor) -> None:
        grads: dict[int, torch.Tensor] = {id(loss): torch.ones_like(loss)}
        for name, leaves, outs in reversed(self._records):
            pairs = [(o, grads.pop(id(o))) for o in outs if id(o) in grads]
            if not pairs:
                continue
            w, c = time.perf_counter(), time.process_time()
            torch.autograd.backward([o for o, _ in pairs], [g for _, g in pairs])
            self.bwd[name] += time.perf_counter() - w
            self.cpu_bwd[name] += time.process_time() - c
            for leaf in leaves:
                if leaf.grad is not None:
                    src = self._producer[id(leaf)]
                    grads[id(src)] = grads[id(src)] + leaf.grad if id(src) in grads else leaf.grad


def segmented_loss(policy, batch, seg: Segments) -> torch.Tensor:
    """``policy.loss(batch)`` for a batch that carries ``lang_emb``/``lang_mask``, cut into segments."""
    from robobert.policy.vision import sincos_2d

    cfg = policy.config
    queries, qmask = seg("connector", policy.connector, batch["lang_emb"], batch["lang_mask"])
    film = seg("FiLM", policy.vision_film, queries, qmask) if policy.language_conditioned_vision else None
    tokens = {}
    enc = policy.vision
    for cam in cfg.cameras:
        x = batch["images"][cam]
        b, to = x.shape[:2]
        pixels = seg("vision", lambda v: policy.preprocess(v.reshape(-1, *v.shape[2:]), cfg.vision.size_for(cam)), x)
        f = None if film is None else seg("FiLM", lambda v: v.repeat_interleave(to, dim=0), film)
        h = pixels
        for i, block in enumerate(enc.blocks):
            h = seg("vision", block, h)
            if f is not None:
                h = seg("FiLM", lambda hh, ff, lin=enc.film[i]: _film(hh, lin(ff)), h, f)
        tokens[cam] = seg("vision", lambda hh, b=b, to=to: _tokens(enc.out(hh), enc.dim, sincos_2d).unflatten(0, (b, to)),
                          h)
    kp = policy.fusion.keypoints
    policy.fusion.keypoints = None
    try:
        fused = seg("fusion", lambda q, m, *t: policy.fusion(q, m, dict(zip(cfg.cameras, t))), queries, qmask,
                    *[tokens[c] for c in cfg.cameras])
    finally:
        policy.fusion.keypoints = kp
    if kp is not None:
        points = seg("keypoints", lambda *t: kp(dict(zip(cfg.cameras, t))), *[tokens[c] for c in cfg.cameras])
        fused = seg("fusion", lambda a, p: torch.cat([a, p.to(a.dtype)], dim=-1), fused, points)
    cond = seg("fusion", lambda v: v.flatten(1), fused)
    target = policy.normalizer.normalize(batch["actions"].to(policy.device))
    valid = ~batch["action_is_pad"].bool()
    diff = policy.diffusion
    noise = torch.randn_like(target)
    steps = torch.randint(0, diff.cfg.train_timesteps, (target.shape[0],))
    noisy = diff.train_scheduler.add_noise(target, noise, steps)
    pred = seg("UNet", lambda x, c: policy.head(x, steps, c), noisy, cond)
    goal = noise if diff.cfg.prediction == "epsilon" else target

    def mse(p):
        err = (p - goal).pow(2)
        weight = valid.to(err.dtype)[..., None].expand_as(err)
        return (err * weight).sum() / weight.sum().clamp_min(1.0)

    return seg("diffusion loss", mse, pred)


def check_segments(policy, batch, trainable) -> None:
    """Exit when the segmented loss or its gradients differ from ``policy.loss``'s on ``batch``."""
    torch.manual_seed(0)
    ref, _ = policy.loss(batch)
    ref_grads = torch.autograd.grad(ref, trainable, allow_unused=True)
    torch.manual_seed(0)
    seg = Segments()
    got = segmented_loss(policy, batch, seg)
    for p in trainable:
        p.grad = None
    seg.backward(got)
    if not torch.allclose(ref, got, rtol=1e-5, atol=1e-6):
        raise SystemExit(f"the segmented loss {float(got)} differs from policy.loss {float(ref)}")
    for p, g in zip(trainable, ref_grads):
        if (g is None) != (p.grad is None) or (g is not None and not torch.allclose(g, p.grad, rtol=1e-3, atol=1e-6)):
            raise SystemExit("the segmented backward gives other gradients than policy.loss")


def _film(h: torch.Tensor, gb: torch.Tensor) -> torch.Tensor:
    gamma, beta = gb.chunk(2, dim=-1)
    return h * (1 + gamma[:, :, None, None]) + beta[:, :, None, None]


def _tokens(x: torch.Tensor, dim: int, sincos_2d) -> torch.Tensor:
    h, w = x.shape[-2:]
    return x.flatten(2).transpose(1, 2) + sincos_2d(h, w, dim, x.device)


def profile(store: Path, args) -> dict[str, list[tuple[float, float]]]:
    from robobert.data import DataConfig, build_datasets
    from robobert.policy import RoboBERTPolicy, make_preset
    from robobert.train import EMA, EMAConfig, TrainConfig
    from robobert.train.batches import to_device
    from robobert.train.optim import build_optimizer
    from robobert.train.sampler import BatchStream, DataPosition
    from robobert.train.config import STAGE_FREEZING
    from robobert.train.stage import make_augmenter

    cfg = make_preset(args.preset)
    if args.obs_steps is not None:
        cfg = cfg.replace(n_obs_steps=args.obs_steps)
    if args.down_dims is not None:
        cfg = cfg.replace(unet=cfg.unet.replace(down_dims=args.down_dims))
    if args.freeze_blocks is not None:
        cfg = cfg.replace(vision=cfg.vision.replace(freeze_blocks=args.freeze_blocks))
    sizes = {} if args.stored_size else {c: cfg.vision.size_for(c) for c in cfg.cameras if cfg.vision.size_for(c)}
    data = DataConfig(path=str(store), val_fraction=0.0, use_proprio=cfg.proprio_dim > 0, image_sizes=sizes)
    ds, _ = build_datasets(data, cfg)
    policy = RoboBERTPolicy(cfg)
    policy.set_action_stats(ds.action_stats)
    policy.freeze(STAGE_FREEZING["stage1"])
    policy.train()
    tc = TrainConfig(batch_size=args.batch_size)
    opt = build_optimizer(policy.parameter_groups(tc), tc)
    trainable = [p for p in policy.parameters() if p.requires_grad]
    ema = EMA(policy, EMAConfig())
    augmenter, gen = make_augmenter(data.augment, torch.device("cpu"), 0)
    stream = BatchStream(ds, batch_size=args.batch_size, seed=0, num_workers=args.num_workers, start=DataPosition(),
                         rank=0, world_size=1, pin_memory=False)
    rows: dict[str, list[tuple[float, float]]] = defaultdict(list)
    checked = False

    def timed(name, fn, *a):
        w, c = time.perf_counter(), time.process_time()
        out = fn(*a)
        rows_now[name] = (time.perf_counter() - w, time.process_time() - c)
        return out

    for rep in range(args.repeats + 1):
        rows_now: dict[str, tuple[float, float]] = {}
        w_step = time.perf_counter()
        batch = timed("data wait", lambda: to_device(next(stream), torch.device("cpu")))
        batch = timed("augmentations", augmenter.images, batch, gen)
        batch = dict(batch)
        emb, mask = timed("text (frozen, cached)", policy.encode_instructions, list(batch["instruction"]))
        batch["lang_emb"], batch["lang_mask"] = emb, mask
        batch = timed("mixup", augmenter.mixup, batch, gen)
        if not checked:  # the segmented step computes the real loss and the real gradients
            check_segments(policy, batch, trainable)
            opt.zero_grad(set_to_none=True)
            checked = True
        seg = Segments()
        loss = segmented_loss(policy, batch, seg)
        seg.backward(loss)
        for name in seg.fwd:
            rows_now[name] = (seg.fwd[name] + seg.bwd.get(name, 0.0), seg.cpu_fwd[name] + seg.cpu_bwd.get(name, 0.0))
            rows_now[name + " fwd"] = (seg.fwd[name], seg.cpu_fwd[name])
            rows_now[name + " bwd"] = (seg.bwd.get(name, 0.0), seg.cpu_bwd.get(name, 0.0))

        def optimizer_step():
            torch.nn.utils.clip_grad_norm_(trainable, 1.0)
            opt.step()
            opt.zero_grad(set_to_none=True)

        timed("optimizer", optimizer_step)
        timed("EMA", ema.update, policy)
        rows_now["step"] = (time.perf_counter() - w_step, float("nan"))
        if rep > 0:  # the first step warms up
            for k, v in rows_now.items():
                rows[k].append(v)
    stream.close()
    return rows


def table(rows: dict[str, list[tuple[float, float]]]) -> str:
    med = {k: (statistics.median(w for w, _ in v), statistics.median(c for _, c in v)) for k, v in rows.items()}
    total = sum(med[k][0] for k in ORDER if k in med)
    lines = ["| part | forward ms | backward ms | wall ms | share | CPU ms |", "|---|---:|---:|---:|---:|---:|"]
    for k in ORDER:
        if k not in med:
            continue
        f = med.get(k + " fwd", (float("nan"),))[0] * 1000
        b = med.get(k + " bwd", (float("nan"),))[0] * 1000
        fb = (f"{f:.0f}", f"{b:.0f}") if k + " fwd" in med else ("", "")
        lines.append(f"| {k} | {fb[0]} | {fb[1]} | {med[k][0] * 1000:.0f} | {med[k][0] / total:.0%} | "
                     f"{med[k][1] * 1000:.0f} |")
    lines.append(f"| **sum of parts** | | | {total * 1000:.0f} | 100% | "
                 f"{sum(med[k][1] for k in ORDER if k in med) * 1000:.0f} |")
    lines.append(f"| whole step (wall) | | | {med['step'][0] * 1000:.0f} | | |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", choices=["tiny"], default="tiny")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--num-workers", type=int, default=0)
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: one per free core)")
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--frames", type=int, default=160)
    p.add_argument("--static-size", type=int, default=200, help="stored static camera size (CALVIN: 200)")
    p.add_argument("--gripper-size", type=int, default=84, help="stored gripper camera size (CALVIN: 84)")
    p.add_argument("--stored-size", action="store_true",
                   help="batches at the stored size, resized by the policy in the step (as before image_sizes)")
    p.add_argument("--obs-steps", type=int, default=None, help="observation frames per sample (the quickstart: 1)")
    p.add_argument("--down-dims", type=int_list, default=None,
                   metavar="C1,C2,C3", help="the action head's UNet widths (tiny: 64,128,256)")
    p.add_argument("--freeze-blocks", type=int, default=None,
                   help="leading CNN blocks frozen in stage 1 (vision.freeze_blocks; tiny: none)")
    args = p.parse_args(argv)
    configure(args.threads)
    print(f"machine: {machine_line()}", flush=True)
    with tempfile.TemporaryDirectory(prefix="robobert-profile-") as tmp:
        store = make_store(Path(tmp), args.episodes, args.frames, args.static_size, args.gripper_size)
        rows = profile(store, args)
    shape = "".join(f", {k} {v}" for k, v in (("obs_steps", args.obs_steps), ("down_dims", args.down_dims),
                                                            ("freeze_blocks", args.freeze_blocks)) if v)
    print(f"{args.preset} preset{shape}, batch {args.batch_size}, cameras {args.static_size}/{args.gripper_size} px stored, "
          f"{'augmented at the stored size' if args.stored_size else 'resized to the policy input as samples are made'}, "
          f"stage-1 freezing, fp32, num_workers {args.num_workers}, median of {args.repeats} steps:")
    print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
