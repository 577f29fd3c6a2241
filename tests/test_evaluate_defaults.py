"""Evaluation defaults from the checkpoint: training records the store's camera sizes in the policy
folder, ``robobert eval`` renders at them unless told otherwise (and warns when told otherwise), and a
folder without the record falls back to CALVIN's sizes and says so."""

from __future__ import annotations

import json
import shutil

import pytest
import torch

from robobert.cli import main
from robobert.evaluate.defaults import FALLBACK_SIZES, checkpoint_camera_sizes
from robobert.evaluate.runner import EvalConfig, build_env, with_camera_sizes
from robobert.policy.demonstrations import RECORD_NAME, DemoRecord, load_record

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A micro policy trained for two steps on a store recorded at 96x96 (static) and 84x84 (gripper)."""
    from robobert.train import train
    from robobert.train.testing import micro_run_config, micro_setup

    root = tmp_path_factory.mktemp("defaults")
    setup = micro_setup(root, n_episodes=2, frames_per_episode=20, static_size=96, gripper_size=84)
    result = train(micro_run_config(setup, root / "run", recipe="direct", steps=2, checkpoint_every=2),
                   progress=False)
    assert result.completed
    return result.policy_dir


def test_training_records_the_store_camera_sizes_in_every_policy_folder(trained):
    record = load_record(trained)
    assert record is not None
    assert record.camera_sizes == {"rgb_static": (96, 96), "rgb_gripper": (84, 84)}
    assert record.store == "store" and record.source_format and record.frames > 0
    # the checkpoints' policy folders carry it too (an evaluation may start from any of them)
    run = trained.parent
    step_policies = list(run.glob("*/checkpoints/step_*/policy"))
    assert step_policies and all(load_record(p) == record for p in step_policies)
    from robobert.policy import RoboBERTPolicy

    assert RoboBERTPolicy.from_pretrained(trained).demonstrations == record


def test_eval_renders_at_the_checkpoint_sizes_and_says_so(trained, tmp_path, capsys):
    out = tmp_path / "eval"
    rc = main(["eval", str(trained), "--chains", "1", "--max-steps", "2", "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert "note: camera sizes of policy's demonstrations: rgb_static 96x96, rgb_gripper 84x84" in err
    assert "warning" not in err
    saved = json.loads((out / "eval_config.json").read_text())
    assert saved["static_size"] == [96, 96] and saved["gripper_size"] == [84, 84]
    cfg = with_camera_sizes(EvalConfig(policy="checkpoint", checkpoint=str(trained), chains=1), log=lambda m: None)
    env = build_env(cfg)
    try:
        obs = env.reset_to({"led": 0, "lightbulb": 0, "slider": "right", "drawer": "closed", "red_block": "table",
                            "blue_block": "slider_left", "pink_block": "table", "grasped": 0}, 0)
        assert obs["rgb_obs"]["rgb_static"].shape == (96, 96, 3)
        assert obs["rgb_obs"]["rgb_gripper"].shape == (84, 84, 3)
    finally:
        env.close()


def test_other_sizes_than_the_demonstrations_warn(trained, tmp_path, capsys):
    out = tmp_path / "eval"
    rc = main(["eval", str(trained), "--chains", "1", "--max-steps", "1", "--static-size", "200", "--out", str(out),
               "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert ("warning: rgb_static at 200x200, but policy was trained on 96x96 demonstrations" in err
            and "leave --static-size out to use 96x96" in err)
    assert "rgb_gripper 84x84" in err  # the size not given still comes from the record
    assert json.loads((out / "eval_config.json").read_text())["static_size"] == [200, 200]
    messages: list[str] = []
    same = with_camera_sizes(EvalConfig(policy="checkpoint", checkpoint=str(trained), static_size=(96, 96),
                                        gripper_size=(84, 84)), log=messages.append)
    assert messages == [] and same.static_size == (96, 96)


def test_a_checkpoint_without_the_record_falls_back_and_says_so(trained, tmp_path):
    old = tmp_path / "old"
    shutil.copytree(trained, old)
    (old / RECORD_NAME).unlink()
    messages: list[str] = []
    cfg = with_camera_sizes(EvalConfig(policy="checkpoint", checkpoint=str(old)), log=messages.append)
    assert (cfg.static_size, cfg.gripper_size) == (FALLBACK_SIZES["static_size"], FALLBACK_SIZES["gripper_size"])
    assert len(messages) == 1 and "has no record of its demonstrations' camera sizes" in messages[0]
    assert "rgb_static 200x200, rgb_gripper 84x84 (CALVIN's)" in messages[0]
    # the scripted experts have no checkpoint: CALVIN's sizes, nothing to say
    quiet: list[str] = []
    assert with_camera_sizes(EvalConfig(policy="expert"), log=quiet.append).static_size == (200, 200) and not quiet


def test_a_damaged_record_is_an_error(trained, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(trained, broken)
    (broken / RECORD_NAME).write_text('{"camera_sizes": {"rgb_static": [2, 96]}}')
    with pytest.raises(ValueError, match=RECORD_NAME):
        checkpoint_camera_sizes(broken, {})
    assert DemoRecord(camera_sizes={"cam": (10, 12)}).size_of("cam") == (10, 12)
