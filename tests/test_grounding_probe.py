"""``experiments/grounding_probe.py`` on a tiny run: the policy's own grounding head, and a linear readout
fitted on frozen tokens (what a policy trained without the objective gets)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from robobert.data import convert
from robobert.policy.configuration import GroundingConfig
from robobert.task_model import OBJECTS
from robobert.sim.recorder import CollectConfig, collect
from robobert.train import train
from robobert.train.testing import micro_run_config, micro_setup

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"
torch.set_num_threads(1)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("probe")
    base = micro_setup(root / "micro", n_episodes=2, frames_per_episode=20)
    rec = collect(CollectConfig(out=str(root / "rec"), scenes=["A"], tasks=["turn_on_led"], episodes_per_task=1,
                                static_size=(32, 32), gripper_size=(32, 32), max_steps=150), progress=False)
    store = convert(rec, root / "store", progress=False)
    cfg = micro_run_config(base, root / "run", recipe="stage1", steps=3, checkpoint_every=3, grounding_weight=1.0)
    policy = cfg.policy.replace(grounding=GroundingConfig(objects=OBJECTS), proprio_dim=0)
    cfg = cfg.replace(policy=policy, data=cfg.data.replace(path=str(store.path), use_proprio=False))
    assert train(cfg, progress=False).completed
    return root / "run"


@pytest.mark.parametrize("readout", ["head", "fit"])
def test_the_probe_prints_a_table_per_object_and_camera(run, tmp_path, readout):
    out = tmp_path / "probe.json"
    proc = subprocess.run([sys.executable, str(EXPERIMENTS / "grounding_probe.py"), str(run), "--scene", "D",
                           "--readout", readout, "--tasks", "turn_on_led,lift_red_block_table", "--demos", "1",
                           "--every", "10", "--fit-frames", "40", "--fit-steps", "5", "--threads", "1",
                           "--json", str(out)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = [line for line in proc.stdout.splitlines() if line.startswith("| ")]
    assert [r.split("|")[1].strip() for r in rows[1:]] == [*OBJECTS, "instruction's object"]
    data = json.loads(out.read_text())
    assert data["readout"] == readout and data["frames"] > 0
    button = data["errors"]["button"]["rgb_static"]
    assert button["n"] > 0 and 0 <= button["median"] <= button["p90"] < 60  # pixels of a 32-pixel image
    assert data["errors"]["instruction's object"]["rgb_static"]["n"] > 0


def test_a_policy_folder_needs_its_store(run):
    proc = subprocess.run([sys.executable, str(EXPERIMENTS / "grounding_probe.py"), str(run / "policy")],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0 and "pass --store" in proc.stderr


def test_the_probe_on_still_frames_of_a_moved_layout(run, tmp_path):
    out = tmp_path / "still.json"
    proc = subprocess.run([sys.executable, str(EXPERIMENTS / "grounding_probe.py"), str(run), "--scene", "B",
                           "--readout", "head", "--still", "6", "--still-jitter", "0.1", "--still-swap", "1",
                           "--threads", "1", "--json", str(out)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "6 frames in random still poses (fixtures moved by up to 0.1 m, swap 1.0)" in proc.stdout
    data = json.loads(out.read_text())
    assert data["frames"] == 6 and data["errors"]["button"]["rgb_static"]["n"] >= 4  # the arm may hide it
