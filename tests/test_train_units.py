"""Unit tests of the training area's parts: EMA, schedule, sampler, checkpoint state, configs, metrics."""

from __future__ import annotations

import json
import math
import random

import numpy as np
import pytest
import torch
from torch import nn

from robobert.config import ConfigError
from robobert.train.checkpoint import (CheckpointError, capture_rng, latest_checkpoint, load_checkpoint,
                                       restore_rng, save_checkpoint)
from robobert.train.config import RunConfig, StageConfig, TrainConfig
from robobert.train.ema import EMA, EMAConfig, ema_decay
from robobert.train.logging import MetricsLogger, plot_loss_curve, read_metrics
from robobert.train.optim import build_optimizer, build_scheduler, lr_factor
from robobert.train.sampler import DataPosition, EpochBatchSampler

torch.set_num_threads(1)


class _Net(nn.Module):
    def __init__(self):
        super().__init__()
        self.a = nn.Linear(4, 3)
        self.b = nn.Linear(3, 2)
        self.register_buffer("count", torch.zeros(()))

    def save_pretrained(self, folder):  # what checkpoints call to export the EMA weights
        from safetensors.torch import save_file

        folder.mkdir(parents=True, exist_ok=True)
        save_file({k: v.contiguous() for k, v in self.state_dict().items()}, str(folder / "model.safetensors"))


class _SingleProcess:
    """The part of accelerate.Accelerator the checkpoint functions use, for one process."""

    process_index, num_processes, is_main_process = 0, 1, True

    def wait_for_everyone(self):
        pass


# ------------------------------------------------------------------------------------------ EMA

def test_ema_power_schedule_starts_at_zero_and_rises_to_max():
    cfg = EMAConfig(schedule="power", power=0.75, max_decay=0.99)
    decays = [ema_decay(cfg, k) for k in range(1, 2000)]
    assert decays[0] == 0.0
    assert all(b >= a for a, b in zip(decays, decays[1:]))
    assert decays[1] == pytest.approx(1 - 2 ** -0.75)
    assert decays[-1] == 0.99 and 0.9 < decays[100] < 0.99
    fixed = EMAConfig(schedule="fixed", decay=0.9, update_after_step=3)
    assert [ema_decay(fixed, k) for k in (1, 4, 5, 50)] == [0.0, 0.0, 0.9, 0.9]


def test_ema_update_averages_trainable_keeps_frozen_and_copies_buffers():
    torch.manual_seed(0)
    net = _Net()
    net.b.weight.requires_grad_(False)
    ema = EMA(net, EMAConfig(schedule="fixed", decay=0.5))
    start = {k: v.clone() for k, v in net.state_dict().items()}
    with torch.no_grad():
        for p in net.parameters():
            if p.requires_grad:
                p.add_(1.0)
        net.count.fill_(7)
    ema.update(net)  # first update: decay 0 -> plain copy
    assert torch.equal(ema.model.a.weight, net.a.weight)
    with torch.no_grad():
        for p in net.parameters():
            if p.requires_grad:
                p.add_(2.0)
    assert ema.update(net) == 0.5
    assert torch.allclose(ema.model.a.weight, start["a.weight"] + 2.0)   # 0.5 * (w+1) + 0.5 * (w+3)
    assert torch.allclose(ema.model.b.bias, start["b.bias"] + 2.0)
    assert torch.equal(ema.model.b.weight, start["b.weight"])           # frozen: as created (= raw)
    assert float(ema.model.count) == 7.0
    assert not any(p.requires_grad for p in ema.model.parameters())


# -------------------------------------------------------------------------------- optimisation

def test_lr_schedule_warms_up_linearly_then_cosine_to_floor():
    cfg = TrainConfig(steps=110, warmup_steps=10, min_lr_ratio=0.1)
    f = [lr_factor(s, cfg) for s in range(110)]
    assert f[0] == pytest.approx(1 / 11) and f[9] == pytest.approx(10 / 11)
    assert f[10] == pytest.approx(1.0)
    assert f[60] == pytest.approx(0.1 + 0.9 * 0.5)
    assert lr_factor(110, cfg) == pytest.approx(0.1)
    assert all(b <= a for a, b in zip(f[10:], f[11:]))
    assert lr_factor(50, TrainConfig(steps=100, warmup_steps=0, schedule="constant")) == 1.0


def test_optimizer_keeps_per_group_learning_rates_under_the_schedule():
    net = _Net()
    cfg = TrainConfig(steps=20, warmup_steps=4, lr=1e-3)
    groups = [{"name": "encoder", "params": list(net.a.parameters()), "lr": 1e-5},
              {"name": "policy", "params": list(net.b.parameters()), "lr": 1e-3}]
    opt = build_optimizer(groups, cfg)
    sched = build_scheduler(opt, cfg)
    for _ in range(6):
        opt.step()
        sched.step()
    lrs = [g["lr"] for g in opt.param_groups]
    assert lrs[0] / lrs[1] == pytest.approx(1e-2)
    assert lrs[1] == pytest.approx(1e-3 * lr_factor(6, cfg))


def test_optimizer_refuses_a_stage_with_nothing_to_train():
    net = _Net()
    net.requires_grad_(False)
    with pytest.raises(ValueError, match="no trainable parameters"):
        build_optimizer([{"params": list(net.parameters())}], TrainConfig())


# ------------------------------------------------------------------------------------- sampler

def test_sampler_shards_are_disjoint_and_epochs_reshuffle():
    per_rank = [list(EpochBatchSampler(50, 4, seed=1, epoch=0, rank=r, world_size=3)) for r in range(3)]
    flat = [i for rank in per_rank for b in rank for i in b]
    assert len(per_rank[0]) == 50 // 12 and len(flat) == len(set(flat)) == 48
    assert all(len(b) == 4 for rank in per_rank for b in rank)
    e0 = list(EpochBatchSampler(50, 5, seed=1, epoch=0))
    e1 = list(EpochBatchSampler(50, 5, seed=1, epoch=1))
    assert e0 != e1
    assert list(EpochBatchSampler(50, 5, seed=1, epoch=0)) == e0
    assert list(EpochBatchSampler(50, 5, seed=1, epoch=0, start_batch=3)) == e0[3:]


def test_sampler_names_a_too_small_dataset():
    with pytest.raises(ValueError, match="fewer than one global batch"):
        EpochBatchSampler(5, 4, seed=0, epoch=0, world_size=2)


# ---------------------------------------------------------------------------------- checkpoint

def test_rng_states_round_trip():
    gen = torch.Generator().manual_seed(3)
    meta, tensors = capture_rng({"aug": gen})
    meta = json.loads(json.dumps(meta))            # must survive JSON
    first = (torch.rand(3), np.random.rand(3), random.random(), torch.rand(2, generator=gen))
    restore_rng(meta, tensors, {"aug": gen})
    second = (torch.rand(3), np.random.rand(3), random.random(), torch.rand(2, generator=gen))
    assert torch.equal(first[0], second[0]) and np.array_equal(first[1], second[1])
    assert first[2] == second[2] and torch.equal(first[3], second[3])


def _trained(seed=0):
    torch.manual_seed(seed)
    net = _Net()
    cfg = TrainConfig(steps=10, warmup_steps=2)
    opt = build_optimizer([{"params": list(net.parameters())}], cfg)
    sched = build_scheduler(opt, cfg)
    ema = EMA(net, cfg.ema)
    for _ in range(3):
        loss = net.b(net.a(torch.randn(8, 4))).pow(2).mean()
        loss.backward()
        opt.step()
        sched.step()
        opt.zero_grad()
        ema.update(net)
    return net, opt, sched, ema


def test_checkpoint_restores_weights_optimizer_schedule_ema_exactly(tmp_path):
    net, opt, sched, ema = _trained(0)
    acc = _SingleProcess()
    path = save_checkpoint(tmp_path, 3, model=net, ema=ema, optimizer=opt, scheduler=sched,
                           position=DataPosition(1, 2), accelerator=acc)
    assert not list(tmp_path.glob("*.pkl")) and not list(path.rglob("*.pt"))
    net2, opt2, sched2, ema2 = _trained(1)   # different values everywhere
    state = load_checkpoint(path, model=net2, ema=ema2, optimizer=opt2, scheduler=sched2, accelerator=acc)
    assert state.step == 3 and state.position == DataPosition(1, 2)
    for a, b in zip(net.state_dict().values(), net2.state_dict().values()):
        assert torch.equal(a, b)
    for a, b in zip(ema.state_dict().values(), ema2.state_dict().values()):
        assert torch.equal(a, b)
    assert ema2.num_updates == 3 and sched2.last_epoch == sched.last_epoch
    s1, s2 = opt.state_dict(), opt2.state_dict()
    for k in s1["state"]:
        for name in ("exp_avg", "exp_avg_sq", "step"):
            assert torch.equal(s1["state"][k][name], s2["state"][k][name])
    assert [g["lr"] for g in opt2.param_groups] == [g["lr"] for g in opt.param_groups]


def test_latest_checkpoint_ignores_unfinished_and_prunes_old(tmp_path):
    net, opt, sched, ema = _trained(0)
    acc = _SingleProcess()
    for step in (1, 2, 3):
        save_checkpoint(tmp_path, step, model=net, ema=ema, optimizer=opt, scheduler=sched,
                        position=DataPosition(), accelerator=acc, keep=2)
    assert sorted(p.name for p in tmp_path.glob("step_*")) == ["step_0000002", "step_0000003"]
    (tmp_path / ".tmp-step_0000004" / "state").mkdir(parents=True)   # a save killed half-way
    assert latest_checkpoint(tmp_path).name == "step_0000003"
    (tmp_path / "latest.json").unlink()
    assert latest_checkpoint(tmp_path).name == "step_0000003"


def test_corrupt_checkpoint_is_named(tmp_path):
    net, opt, sched, ema = _trained(0)
    acc = _SingleProcess()
    path = save_checkpoint(tmp_path, 1, model=net, ema=ema, optimizer=opt, scheduler=sched,
                           position=DataPosition(), accelerator=acc)
    (path / "state" / "model.safetensors").write_bytes(b"\x80\x04pickle-not-safetensors")
    with pytest.raises(CheckpointError, match="model.safetensors.*corrupt"):
        load_checkpoint(path, model=net, ema=ema, optimizer=opt, scheduler=sched, accelerator=acc)


# ---------------------------------------------------------------------------------------- config

def test_run_config_round_trips_and_validates(tmp_path):
    cfg = RunConfig(out=str(tmp_path), recipe="direct")
    cfg.save(tmp_path / "run_config.json")
    again = RunConfig.load(tmp_path / "run_config.json")
    assert again.to_dict() == cfg.to_dict() and again.stage_names() == ["direct"]
    assert RunConfig(recipe="two-stage").stage_names() == ["stage1", "stage2"]
    with pytest.raises(ConfigError, match="init_from"):
        RunConfig(recipe="stage2")
    with pytest.raises(ConfigError, match="grad_accum"):
        TrainConfig(grad_accum=0)
    with pytest.raises(ConfigError, match="stage1.freeze"):
        RunConfig(stage1=StageConfig(freeze="stage2"))
    data = cfg.to_dict()
    data["stage1"]["train"]["lr"] = "fast"
    with pytest.raises(ConfigError, match="lr"):
        RunConfig.from_dict(data)


# --------------------------------------------------------------------------------------- logging

def test_metrics_csv_is_truncated_on_resume_and_plotted(tmp_path):
    log = MetricsLogger(tmp_path, tensorboard=False)
    for s in range(1, 6):
        log.log(s, {"train/loss": 1.0 / s})
    log.log(5, {"val/diffusion_loss": 0.3})
    log.close()
    log = MetricsLogger(tmp_path, tensorboard=False, resume_step=3)   # resumed from the step-3 checkpoint
    log.log(4, {"train/loss": 0.2})
    log.close()
    rows = read_metrics(tmp_path / "metrics.csv")
    assert [r["step"] for r in rows] == [1, 2, 3, 4]
    assert math.isclose(rows[-1]["train/loss"], 0.2)
    png = plot_loss_curve(tmp_path / "metrics.csv", tmp_path / "loss.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_tensorboard_events_are_written_when_enabled(tmp_path):
    pytest.importorskip("tensorboard")
    log = MetricsLogger(tmp_path, tensorboard=True)
    log.log(1, {"train/loss": 0.5})
    log.close()
    assert list((tmp_path / "tensorboard").glob("events.out.tfevents.*"))


def test_autocast_precision_choice():
    from robobert.train.trainer import resolve_precision

    cpu = torch.device("cpu")
    assert resolve_precision("auto", cpu) is None
    assert resolve_precision("fp32", cpu) is None
    assert resolve_precision("bf16", cpu) is torch.bfloat16


def test_epochs_resolve_to_steps_and_paper_stages_follow_the_official_settings():
    from robobert.train.config import paper_stages

    tc = TrainConfig(epochs=2.5, batch_size=8, grad_accum=2)
    assert tc.resolve_steps(100, world_size=2).steps == math.ceil(2.5 * (100 // 16) / 2)
    assert TrainConfig(steps=7).resolve_steps(100).steps == 7
    stages = paper_stages()
    assert stages["stage1"].language == "standard" and stages["stage2"].language == "natural+standard"
    assert stages["stage1"].train.epochs == 10 and stages["stage2"].train.epochs == 5
    assert stages["stage1"].train.lr == 2e-5 and stages["stage1"].train.batch_size == 64
    assert stages["stage1"].train.warmup_steps == 500


def test_cli_paper_preset_takes_the_official_optimisation(tmp_path):
    import argparse

    from robobert.train.commands import build_run_config, register

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    args = parser.parse_args(["train", "--preset", "paper", "--data", "STORE", "--out", str(tmp_path),
                              "--epochs-stage2", "15"])
    cfg = build_run_config(args)
    assert cfg.policy.name == "paper" and cfg.stage1.train.epochs == 10 and cfg.stage2.train.epochs == 15
    args = parser.parse_args(["train", "--preset", "paper", "--data", "STORE", "--out", str(tmp_path),
                              "--steps-stage1", "100"])
    assert build_run_config(args).stage1.train.epochs is None
    assert build_run_config(args).stage1.train.steps == 100


def test_validation_mse_counts_only_unpadded_steps_and_restores_rng():
    from robobert.train.validation import validate

    class Offset(nn.Module):
        """predict_chunk returns the demonstrated actions + 1 on the first half of the horizon, + 3 after."""

        def __init__(self):
            super().__init__()
            self.w = nn.Parameter(torch.zeros(()))

        def loss(self, batch):
            return torch.tensor(0.25), {}

        def predict_chunk(self, images, instruction, proprio=None, generator=None):
            a = self.current["actions"].clone()
            a[:, :2] += 1.0
            a[:, 2:] += 3.0
            return a

    policy = Offset()
    actions = torch.randn(2, 4, 3)
    pad = torch.tensor([[False, False, True, True], [False, False, True, True]])
    batch = {"images": {"cam": torch.zeros(2, 1, 4, 4, 3, dtype=torch.uint8)}, "actions": actions,
             "action_is_pad": pad, "instruction": ["a", "b"]}
    policy.current = batch
    torch.manual_seed(5)
    expected_next = torch.rand(3)
    torch.manual_seed(5)
    metrics = validate(policy, [batch, batch], device=torch.device("cpu"), max_batches=1)
    assert metrics == {"val/diffusion_loss": 0.25, "val/action_mse": 1.0, "val/batches": 1.0}
    assert torch.equal(torch.rand(3), expected_next)       # validation left the global RNG alone
    assert policy.training
