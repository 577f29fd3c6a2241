"""The long-horizon evaluation on the real built-in play table (PyBullet) and the CLI (``--env calvin``:
test_evaluate_calvin.py)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from robobert.evaluate import EvalConfig, evaluate
from robobert.evaluate.envs import PlayTableEvalEnv, playtable_protocol
from robobert.evaluate.policies import CheckpointPolicy, env_obs_to_policy_obs
from robobert.evaluate.runner import RESULTS_FILE
from robobert.evaluate.sequences import first_chains

torch.set_num_threads(1)


def test_playtable_protocol_chains_are_feasible():
    from robobert.sim.tasks import TASKS
    from robobert.task_model import PLAYTABLE

    model = playtable_protocol()
    assert model is PLAYTABLE  # the experts and the recorder ask the same model
    assert model.task_order == TASKS and "push_into_drawer" not in model.task_order
    chains = first_chains(200, model=model)
    for chain in chains:
        state = dict(chain.initial_state)
        for task in chain.tasks:
            assert model.can_attempt(state, task), (chain, task)
            state = model.apply(state, task)
    # the table's physics: a block placed in the slider lands on the uncovered half
    held = dict(led=0, lightbulb=0, slider="right", drawer="closed", red_block="grasped", blue_block="table",
                pink_block="slider_right", grasped=1)
    assert model.apply(held, "place_in_slider")["red_block"] == "slider_left"
    assert model.next_states(dict(held, pink_block="slider_left"), "place_in_slider") == []


def test_scripted_experts_reach_average_length_near_5(tmp_path):
    cfg = EvalConfig(policy="expert", chains=3, scene="D")
    summary = evaluate(cfg, tmp_path, progress=False)
    assert summary["num_chains"] == 3
    assert summary["avg_len"] >= 4.0, summary
    doc = json.loads((tmp_path / "results.json").read_text())
    assert [c["index"] for c in doc["chains"]] == [0, 1, 2]
    assert doc["meta"]["protocol"]["policy_reset"] == "before every subtask"
    # every subtask that succeeded did so within the limit, and the chain list is the fixed one
    fixed = first_chains(3, model=playtable_protocol())
    assert [tuple(c["tasks"]) for c in doc["chains"]] == [c.tasks for c in fixed]


def test_eval_env_renders_at_the_configured_camera_sizes():
    from robobert.evaluate.runner import build_env
    from robobert.task_model import calvin_initial_states

    env = build_env(EvalConfig(policy="noop", scene="D", static_size=(96, 96), gripper_size=(64, 48)))
    try:
        obs = env.reset_to(calvin_initial_states()[0], seed=0)
        assert obs["rgb_obs"]["rgb_static"].shape == (96, 96, 3)
        assert obs["rgb_obs"]["rgb_gripper"].shape == (64, 48, 3)
    finally:
        env.close()
    with pytest.raises(ValueError, match="static_size"):
        EvalConfig(policy="noop", static_size=(4, 4))


def test_do_nothing_scores_zero_and_an_interrupted_cli_run_resumes(tmp_path):
    out = tmp_path / "noop"
    cmd = [sys.executable, "-m", "robobert.cli", "eval", "--policy", "noop", "--chains", "3", "--max-steps", "30",
           "--out", str(out), "--no-progress"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    store = out / RESULTS_FILE
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:
        if store.is_file() and store.read_text().count("\n") >= 1:
            proc.send_signal(signal.SIGINT)  # Ctrl-C after the first finished chain
            break
        time.sleep(0.05)
    _, err = proc.communicate(timeout=120)
    first = store.read_text().splitlines()
    assert 1 <= len(first) <= 3, first
    if len(first) < 3:
        assert proc.returncode == 130 and "resume" in err
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr
    assert "| 3 | 0.0% | 0.0% | 0.0% | 0.0% | 0.0% | 0.00 |" in proc.stdout
    lines = store.read_text().splitlines()
    assert lines[: len(first)] == first and len(lines) == 3  # finished chains kept, the rest run once
    assert sorted(json.loads(line)["index"] for line in lines) == [0, 1, 2]
    for line in lines:
        chain = json.loads(line)
        assert chain["successes"] == 0 and chain["subtasks"][0]["steps"] == 30 and len(chain["subtasks"]) == 1
    doc = json.loads((out / "results.json").read_text())
    assert doc["meta"]["chains_run_this_run"] == 3 - len(first)
    assert (out / "success_by_length.png").is_file() and (out / "results.md").is_file()


def test_cli_rejects_bad_input(tmp_path):
    from robobert.cli import main

    assert main(["eval", str(tmp_path / "missing")]) == 2
    (tmp_path / "empty").mkdir()
    assert main(["eval", str(tmp_path / "empty"), "--out", str(tmp_path / "e"), "--no-progress"]) == 2
    (tmp_path / "empty" / "config.json").write_text("{}")
    (tmp_path / "empty" / "model.safetensors").write_bytes(b"\x80\x04 a pickle, not safetensors")
    assert main(["eval", str(tmp_path / "empty"), "--out", str(tmp_path / "e2"), "--no-progress"]) == 2
    assert main(["eval", "--policy", "noop", "--scene", "Q", "--out", str(tmp_path / "q")]) == 2
    assert main(["eval", "--policy", "noop", "--chains", "0", "--out", str(tmp_path / "z")]) == 2


def test_checkpoint_policy_on_the_table(tmp_path):
    """A randomly initialised micro RoboBERT checkpoint runs through the loop (scores are meaningless)."""
    from robobert.policy import RoboBERTPolicy
    from robobert.policy.testing import make_tiny_bert, micro_config

    cfg = micro_config(cameras=("rgb_static", "rgb_gripper"), action_dim=7,
                       text_encoder_path=str(make_tiny_bert(tmp_path / "bert")))
    policy = RoboBERTPolicy(cfg)
    policy.set_action_stats({k: np.full(7, v, np.float32) for k, v in
                             (("min", -1), ("max", 1), ("mean", 0), ("std", 1))})
    ckpt = policy.save_pretrained(tmp_path / "ckpt")
    wrapped = CheckpointPolicy.from_pretrained(ckpt)
    env = PlayTableEvalEnv(scene="D")
    try:
        obs = env.reset_to(first_chains(1)[0].initial_state, seed=0)
        mapped = env_obs_to_policy_obs(obs, wrapped.cameras, wrapped.proprio_index)
        assert set(mapped["images"]) == {"rgb_static", "rgb_gripper"}
        assert mapped["images"]["rgb_gripper"].shape == (84, 84, 3)
        wrapped.reset()
        action = wrapped.act(obs, env.eval_sentence("open_drawer"))
        assert action.shape == (7,) and abs(action[-1]) == 1.0
    finally:
        env.close()
    summary = evaluate(EvalConfig(policy="checkpoint", checkpoint=str(ckpt), chains=1, max_steps=12), tmp_path / "ev",
                       progress=False)
    assert summary["num_chains"] == 1 and 0 <= summary["avg_len"] <= 5
    with pytest.raises(ValueError, match="rgb_gripper"):
        env_obs_to_policy_obs({"rgb_obs": {"rgb_static": np.zeros((4, 4, 3), np.uint8)}}, ("rgb_gripper",), ())


def test_worker_processes_exit_cleanly_after_the_last_chain(tmp_path):
    """Workers that got their stop sentinel are joined, not terminated: a terminated worker leaves its
    semaphores behind, and Python's resource tracker warns about them when the command exits."""
    from robobert.policy import RoboBERTPolicy
    from robobert.policy.testing import make_tiny_bert, micro_config

    torch.manual_seed(0)
    policy = RoboBERTPolicy(micro_config(text_encoder_path=make_tiny_bert(tmp_path / "bert")))
    policy.set_action_stats({"min": -np.ones(7), "max": np.ones(7)})
    ckpt = policy.save_pretrained(tmp_path / "ckpt")
    cmd = [sys.executable, "-m", "robobert.cli", "eval", str(ckpt), "--chains", "2", "--workers", "2",
           "--max-steps", "5", "--static-size", "48", "--gripper-size", "32", "--out", str(tmp_path / "eval"),
           "--no-progress"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stderr
    assert len((tmp_path / "eval" / RESULTS_FILE).read_text().splitlines()) == 2
    assert "leaked" not in proc.stderr, proc.stderr
