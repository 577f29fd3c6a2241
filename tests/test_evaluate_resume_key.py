"""The evaluation's resume key covers the weights, the camera sizes and every setting that changes
results; a policy camera the environment lacks is a one-line error."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from robobert.config import ConfigError
from robobert.evaluate.runner import KEY_FILE, EvalConfig, evaluate
from robobert.evaluate.sequences import EvalChain
from test_evaluate_loop import STATE, TASKS, counting_env, solver_policy

CHAINS = [EvalChain(i, STATE, TASKS) for i in range(3)]


def _checkpoint(folder, weights: bytes):
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "config.json").write_text("{}")
    (folder / "model.safetensors").write_bytes(weights)
    return folder


def _run(out, ckpt, chains=CHAINS[:2], **kw):
    cfg = EvalConfig(policy="checkpoint", checkpoint=str(ckpt), chains=len(CHAINS), total_chains=1000, **kw)
    return evaluate(cfg, out, counting_env, solver_policy, chains=chains, progress=False)


def test_resume_refuses_other_weights_at_the_same_path_and_other_camera_sizes(tmp_path):
    ckpt = _checkpoint(tmp_path / "ckpt", b"weights-1")
    out = tmp_path / "eval"
    assert _run(out, ckpt)["num_chains"] == 2
    assert _run(out, ckpt, chains=CHAINS)["num_chains"] == 3  # same weights: resumes
    key = json.loads((out / KEY_FILE).read_text())
    assert key["weights_sha256"] and key["static_size"] == [200, 200] and key["device_type"] == "cpu"
    _checkpoint(ckpt, b"weights-2")  # retrained in place
    with pytest.raises(ConfigError, match="weights_sha256"):
        _run(out, ckpt)
    _checkpoint(ckpt, b"weights-1")
    for change in ({"static_size": (96, 96)}, {"gripper_size": (64, 64)}, {"max_steps": 100}):
        with pytest.raises(ConfigError, match=next(iter(change))):
            _run(out, ckpt, **change)
    assert _run(out, ckpt, device="cpu", workers=1, torch_threads=2)["num_chains"] == 2  # these may change
    (out / KEY_FILE).unlink()  # results of an earlier version: nothing to check them against
    with pytest.raises(ConfigError, match="without a resume key"):
        _run(out, ckpt)


def test_a_policy_camera_the_env_lacks_is_a_one_line_error(tmp_path):
    from robobert.policy import RoboBERTPolicy
    from robobert.policy.testing import make_tiny_bert, micro_config

    torch.manual_seed(0)
    policy = RoboBERTPolicy(micro_config(cameras=("rgb_static", "rgb_wrist"),
                                         text_encoder_path=make_tiny_bert(tmp_path / "bert")))
    policy.set_action_stats({"min": -np.ones(7), "max": np.ones(7), "mean": np.zeros(7), "std": np.ones(7)})
    policy.save_pretrained(tmp_path / "ckpt")
    for workers in ("1", "2"):
        r = subprocess.run([sys.executable, "-m", "robobert.cli", "eval", str(tmp_path / "ckpt"), "--chains", "2",
                            "--max-steps", "2", "--static-size", "32", "--gripper-size", "24", "--no-progress",
                            "--workers", workers, "--out", str(tmp_path / f"eval{workers}")],
                           capture_output=True, text=True, timeout=600)
        errors = [line for line in r.stderr.splitlines() if line.startswith("robobert eval:")]
        assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr[-2000:]
        assert len(errors) == 1 and "'rgb_wrist'" in errors[0] and "rgb_gripper" in errors[0]
