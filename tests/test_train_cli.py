"""``robobert train`` as users run it: the CLI in-process, and real subprocesses killed and resumed."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest
import torch
from safetensors.torch import load_file

from robobert.cli import main
from robobert.policy import RoboBERTPolicy
from robobert.train import load_run_config, train
from robobert.train.testing import micro_run_config, micro_setup

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    return micro_setup(tmp_path_factory.mktemp("train_cli_data"))


def test_cli_two_stage_tiny_preset(setup, tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(["train", "--preset", "tiny", "--data", str(setup.store), "--out", str(out), "--recipe", "two-stage",
               "--steps-stage1", "2", "--steps-stage2", "2", "--batch-size", "2", "--warmup", "1",
               "--no-tensorboard", "--quiet"])
    assert rc == 0, capsys.readouterr().err
    assert "policy:" in capsys.readouterr().out
    cfg = load_run_config(out)
    assert cfg.policy.name == "tiny" and cfg.stage1.train.steps == 2 and cfg.stage2.language == "natural+standard"
    policy = RoboBERTPolicy.from_pretrained(out / "policy")
    assert policy.config.name == "tiny"
    assert json.loads((out / "stage2" / "DONE.json").read_text())["steps"] == 2
    # a second stage-2 run from that stage 1, as its own recipe
    rc = main(["train", "--preset", "tiny", "--data", str(setup.store), "--out", str(tmp_path / "again"),
               "--recipe", "stage2", "--init-from", str(out / "stage1" / "policy"), "--steps", "1",
               "--batch-size", "2", "--no-tensorboard", "--quiet"])
    assert rc == 0, capsys.readouterr().err
    assert load_run_config(tmp_path / "again").stage_names() == ["stage2"]
    assert (tmp_path / "again" / "policy" / "model.safetensors").is_file()


def test_cli_names_bad_input(setup, tmp_path, capsys):
    assert main(["train", "--out", str(tmp_path / "r1")]) == 2
    assert "--data" in capsys.readouterr().err
    assert main(["train", "--out", str(tmp_path / "r2"), "--resume"]) == 2
    assert "nothing to resume" in capsys.readouterr().err
    assert main(["train", "--out", str(tmp_path / "r3"), "--data", str(tmp_path / "missing"), "--quiet"]) == 2
    assert "missing" in capsys.readouterr().err
    assert main(["train", "--out", str(tmp_path / "r4"), "--recipe", "stage2", "--data", str(setup.store)]) == 2
    assert "init_from" in capsys.readouterr().err


def _cli(args, **kw):
    """``robobert train ARGS`` in a subprocess at one torch thread (as the in-process runs here): a thread
    count chosen from the cores free at the time would differ between a run and its resumption on a busy
    machine, and so would the float sums that the bit-exact comparisons check."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "TOKENIZERS_PARALLELISM": "false"}
    return subprocess.Popen([sys.executable, "-m", "robobert.cli", "train", *args, "--threads", "1"], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, **kw)


def _wait_for_checkpoint(latest, proc, min_step, timeout=120.0):
    deadline = time.time() + timeout
    while time.time() < deadline:
        if latest.is_file():
            try:
                if json.loads(latest.read_text())["step"] >= min_step:
                    return
            except (json.JSONDecodeError, KeyError):
                pass
        if proc.poll() is not None:
            raise AssertionError(f"training ended before a checkpoint: {proc.stdout.read()}")
        time.sleep(0.01)
    raise AssertionError("no checkpoint appeared")


def test_killed_and_interrupted_run_resumes_to_exactly_the_uninterrupted_parameters(setup, tmp_path):
    steps = 30
    reference = micro_run_config(setup, tmp_path / "reference", recipe="stage1", steps=steps, checkpoint_every=3)
    train(reference, progress=False, threads=1)

    cfg = reference.replace(out=str(tmp_path / "run"))
    cfg.save(tmp_path / "config.json")
    run = tmp_path / "run"
    latest = run / "stage1" / "checkpoints" / "latest.json"
    proc = _cli(["--config", str(tmp_path / "config.json"), "--out", str(run), "--quiet"])
    _wait_for_checkpoint(latest, proc, 3)
    proc.send_signal(signal.SIGKILL)                                   # no chance to clean up
    proc.wait(timeout=60)
    assert not (run / "stage1" / "DONE.json").exists(), "the run finished before it was killed"
    killed_at = json.loads(latest.read_text())["step"]

    proc = _cli(["--out", str(run), "--resume", "--quiet"])
    _wait_for_checkpoint(latest, proc, killed_at + 3)
    proc.send_signal(signal.SIGINT)                                    # Ctrl-C: checkpoint, then exit
    output, _ = proc.communicate(timeout=120)
    if proc.returncode == 130:
        assert "--resume" in output
        stopped = json.loads(latest.read_text())["step"]
        assert killed_at < stopped < steps
    else:
        assert proc.returncode == 0, output                          # it had just finished

    proc = _cli(["--out", str(run), "--resume", "--quiet"])
    output, _ = proc.communicate(timeout=300)
    assert proc.returncode == 0, output
    a = tmp_path / "reference" / "stage1" / "checkpoints" / f"step_{steps:07d}" / "state"
    b = run / "stage1" / "checkpoints" / f"step_{steps:07d}" / "state"
    for name in ("model.safetensors", "ema.safetensors", "optimizer.safetensors"):
        ta, tb = load_file(str(a / name)), load_file(str(b / name))
        assert ta.keys() == tb.keys()
        for k in ta:
            assert torch.equal(ta[k], tb[k]), (name, k)
    rows = (run / "stage1" / "metrics.csv").read_text().strip().splitlines()[1:]
    assert [int(r.split(",")[0]) for r in rows if r.split(",")[1]] == list(range(1, steps + 1))


def test_two_process_ddp_run_on_cpu_and_resume_needs_the_same_world_size(setup, tmp_path):
    cfg = micro_run_config(setup, tmp_path / "run", recipe="stage1", steps=3, checkpoint_every=2)
    cfg.save(tmp_path / "config.json")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "TOKENIZERS_PARALLELISM": "false"}
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                           "-m", "robobert.cli", "train", "--config", str(tmp_path / "config.json"),
                           "--out", str(tmp_path / "run"), "--quiet"],
                          env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert proc.stdout.count("policy:") == 1                            # only the main process reports
    state = tmp_path / "run" / "stage1" / "checkpoints" / "step_0000003" / "state"
    assert json.loads((state / "trainer.json").read_text())["world_size"] == 2
    assert (state / "rng_rank0.safetensors").is_file() and (state / "rng_rank1.safetensors").is_file()
    assert RoboBERTPolicy.from_pretrained(tmp_path / "run" / "policy").config.name == "micro"
    # a single process cannot continue a 2-process run's data split: a clear error, not a silent mix-up
    (tmp_path / "run" / "stage1" / "DONE.json").unlink()
    with pytest.raises(Exception, match="2 process"):
        train(cfg, resume=True, progress=False)


@pytest.mark.parametrize("recipe,first", [("stage1", "stage1"), ("stage2", "stage2"), ("two-stage", "stage1"),
                                          ("direct", "direct")])
def test_init_from_starts_the_recipes_first_stage(tmp_path, recipe, first):
    import argparse

    from robobert.train.commands import build_run_config, register

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    args = parser.parse_args(["train", "--data", str(tmp_path), "--out", str(tmp_path / "run"), "--recipe", recipe,
                              "--init-from", str(tmp_path / "init")])
    cfg = build_run_config(args)
    assert {s: cfg.stage(s).init_from for s in ("stage1", "stage2", "direct")} == {
        s: (str(tmp_path / "init") if s == first else None) for s in ("stage1", "stage2", "direct")}


def test_the_grounding_options_reach_the_policy_config(tmp_path):
    import argparse

    from robobert.train.commands import build_run_config, register

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    args = parser.parse_args(["train", "--data", str(tmp_path), "--out", str(tmp_path / "run"), "--preset", "tiny",
                              "--grounding-condition", "target", "--grounding-target", "named",
                              "--pretrained-grounding", "playtable"])
    grounding = build_run_config(args).policy.grounding
    assert (grounding.condition, grounding.target, grounding.pretrained) == ("target", "named", "playtable")
    plain = build_run_config(parser.parse_args(["train", "--data", str(tmp_path), "--out", str(tmp_path / "b"),
                                                "--preset", "tiny"])).policy.grounding
    assert (plain.condition, plain.target, plain.pretrained) == ("none", "map", None)
    # a pre-stage longer than a stage the recipe does not run: it opens the first stage only
    pre = build_run_config(parser.parse_args(["train", "--data", str(tmp_path), "--out", str(tmp_path / "c"),
                                              "--preset", "tiny", "--recipe", "stage1", "--steps-stage1", "900",
                                              "--steps-stage2", "10", "--grounding-only-steps", "900",
                                              "--grounding-weight", "0.2"]))
    assert (pre.stage1.train.grounding_only_steps, pre.stage2.train.grounding_only_steps,
            pre.direct.train.grounding_only_steps) == (900, 0, 0)


def test_diffusion_samples_reach_every_training_step_and_are_validated(setup, tmp_path, monkeypatch):
    import argparse

    from robobert.config import ConfigError
    from robobert.train.commands import build_run_config, register

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    args = parser.parse_args(["train", "--data", str(setup.store), "--out", str(tmp_path / "run"), "--preset", "tiny",
                              "--diffusion-samples", "3"])
    cfg = build_run_config(args)
    assert cfg.stage1.train.diffusion_samples == 3 and cfg.stage2.train.diffusion_samples == 3
    seen = []
    original = RoboBERTPolicy.loss

    def spy(self, batch, *a, **kw):
        if self.training:
            seen.append(kw.get("diffusion_samples", 1))
        return original(self, batch, *a, **kw)

    monkeypatch.setattr(RoboBERTPolicy, "loss", spy)
    run = micro_run_config(setup, tmp_path / "micro", recipe="stage1", steps=2, checkpoint_every=2, diffusion_samples=2)
    assert train(run, progress=False).completed
    assert seen and set(seen) == {2}
    with pytest.raises(ConfigError, match="diffusion_samples"):
        micro_run_config(setup, tmp_path / "bad", recipe="stage1", steps=2, diffusion_samples=0)
