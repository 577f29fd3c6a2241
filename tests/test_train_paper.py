"""The paper recipe: both sentence kinds in stage 2, CALVIN's own validation split, the authors' loop
settings, a dry run that shows the frame counts, and the one-line offline error."""

from __future__ import annotations

import os
import subprocess
import sys
from collections import Counter

import pytest
import torch

from robobert.cli import main
from robobert.data import DataConfig, SyntheticSpec, WindowShape, build_datasets, convert, make_calvin_dataset
from robobert.data.datasets import describe_data
from robobert.data.language import standard_sentence
from robobert.train import load_run_config
from robobert.train.config import RunConfig, paper_recipe

torch.set_num_threads(1)
SPEC = dict(frames_per_episode=40, static_size=32, gripper_size=24, full_keys=False)  # 2 windows of 16 per episode


@pytest.fixture(scope="module")
def calvin(tmp_path_factory):
    """A CALVIN-format task folder with its training/ and validation/ splits, each converted to a store."""
    root = tmp_path_factory.mktemp("calvin_task")
    train_src = make_calvin_dataset(root / "task" / "training", SyntheticSpec(n_episodes=5, **SPEC))
    val_src = make_calvin_dataset(root / "task" / "validation", SyntheticSpec(n_episodes=2, first_frame=1000,
                                                                             seed=1, **SPEC))
    convert(train_src, root / "train_store", progress=False, workers=1)
    convert(val_src, root / "val_store", progress=False, workers=1)
    return root


def _kinds(dataset, n=400, seed=0):
    torch.manual_seed(seed)
    kinds = Counter()
    for i in torch.randint(0, len(dataset), (n,)).tolist():
        item = dataset[i]
        kinds["standard" if item["instruction"] == standard_sentence(item["task"]) else "natural"] += 1
    return kinds


def test_stage2_samples_both_the_standard_and_the_natural_sentences(calvin):
    for cfg in (RunConfig(), paper_recipe("ABCD"), paper_recipe("ABC")):
        assert cfg.stage1.language == "standard" and cfg.stage2.language == "natural+standard"
        data = cfg.data.replace(path=str(calvin / "train_store"), use_proprio=False)
        windows = WindowShape.of(cfg.policy).replace(cameras=("rgb_static",))
        stage2, _ = build_datasets(data, windows, language=cfg.stage2.language)
        kinds = _kinds(stage2)
        # the sentence is drawn uniformly from the task's pool: its standard sentence and its natural ones
        pools = [stage2.pool[stage2.annotations[int(pos)].task] for pos, _ in stage2.index]
        assert all(any(s == standard_sentence(a.task) for s in stage2.pool[a.task]) and len(stage2.pool[a.task]) > 1
                   for a in stage2.annotations)
        expected = sum(1 / len(p) for p in pools) / len(pools)
        assert abs(kinds["standard"] / 400 - expected) < 0.08 and kinds["natural"] > 100, (kinds, expected)
        stage1, _ = build_datasets(data, windows, language=cfg.stage1.language)
        assert _kinds(stage1) == Counter(standard=400)


def test_paper_recipe_is_the_authors_loop_on_the_whole_training_split():
    cfg = paper_recipe("ABCD")
    for stage in (cfg.stage1, cfg.stage2):
        tc = stage.train
        assert tc.grad_clip is None and tc.precision == "fp32" and not tc.ema.enabled
        assert tc.lr == 2e-5 and tc.batch_size == 64 and tc.warmup_steps == 500
    assert cfg.stage1.train.epochs == 10 and cfg.stage2.train.epochs == 5
    assert paper_recipe("ABC").stage2.train.epochs == 15
    assert cfg.data.val_fraction == 0.0 and cfg.data.window_end == "drop"
    assert cfg.policy.name == "paper" and cfg.policy.normalization == "none"


def test_paper_recipe_trains_on_every_calvin_training_episode(calvin):
    cfg = paper_recipe()
    data = cfg.data.replace(path=str(calvin / "train_store"), use_proprio=False)
    windows = WindowShape.of(cfg.policy).replace(cameras=("rgb_static",))
    train, val = build_datasets(data, windows, language="standard")
    assert val is None and len({a.episode for a in train.annotations}) == 5
    text = describe_data(data, windows)
    assert "training data: 160 frames (10 annotations" in text  # 5 episodes x 2 windows x 16 frames
    assert "validation data: none" in text and "validation/" in text
    train, val = build_datasets(data.replace(val_path=str(calvin / "val_store")), windows, language="standard")
    assert len({a.episode for a in train.annotations}) == 5 and len(val.annotations) == 4


def test_dry_run_on_a_calvin_fixture_prints_train_and_validation_frames(calvin, tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(["train", "--preset", "tiny", "--data", str(calvin / "train_store"), "--val-data",
               str(calvin / "val_store"), "--out", str(out), "--max-steps", "1", "--batch-size", "2",
               "--no-tensorboard", "--quiet"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert "training data: 160 frames (10 annotations" in captured.out
    assert "validation data: 64 frames (4 annotations" in captured.out  # 2 episodes x 2 windows x 16
    cfg = load_run_config(out)
    assert cfg.stage1.train.max_steps == 1 and cfg.data.val_path == str(calvin / "val_store")
    for stage in ("stage1", "stage2"):
        assert (out / stage / "DONE.json").is_file()
        assert '"steps": 1' in (out / stage / "DONE.json").read_text()


def test_cli_paper_switches(tmp_path):
    import argparse

    from robobert.config import ConfigError
    from robobert.train.commands import build_run_config, register

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())

    def build(*extra):
        return build_run_config(parser.parse_args(["train", "--data", "S", "--out", str(tmp_path), *extra]))

    cfg = build("--preset", "paper", "--split", "ABC", "--grad-clip", "1", "--ema", "on", "--precision", "bf16",
                "--stage2-language", "natural", "--val-fraction", "0.1")
    assert cfg.stage2.train.epochs == 15 and cfg.data.augment.scope["mixup"] == ("stage2", "direct")
    assert cfg.stage1.train.grad_clip == 1.0 and cfg.stage1.train.ema.enabled
    assert cfg.stage2.train.precision == "bf16" and cfg.stage2.language == "natural" and cfg.data.val_fraction == 0.1
    cfg = build("--preset", "paper", "--text-encoder", "BERT_DIR", "--vision-model", "CLIP_DIR")
    assert cfg.policy.text.encoder == "BERT_DIR" and cfg.policy.vision.model == "CLIP_DIR"
    assert build("--preset", "tiny", "--grad-clip", "0").stage1.train.grad_clip is None
    with pytest.raises(ConfigError, match="--split"):
        build("--preset", "tiny", "--split", "ABC")
    with pytest.raises(ConfigError, match="CLIP"):
        build("--preset", "tiny", "--vision-model", "CLIP_DIR")


def _offline_train(tmp_path, store, *extra):
    env = {k: v for k, v in os.environ.items() if not k.startswith("HF_")}
    env.update(HF_HUB_OFFLINE="1", TRANSFORMERS_OFFLINE="1", HF_HOME=str(tmp_path / "empty_hf_home"))
    proc = subprocess.run([sys.executable, "-m", "robobert.cli", "train", "--preset", "paper", "--data", str(store),
                           "--out", str(tmp_path / "run"), "--max-steps", "1", "--quiet", *extra],
                          capture_output=True, text=True, timeout=600, env=env)
    errors = [line for line in proc.stderr.splitlines() if line.strip()]
    return proc.returncode, errors


def test_offline_paper_training_is_a_one_line_error_with_exit_code_2(calvin, bert, tmp_path):
    rc, errors = _offline_train(tmp_path, calvin / "train_store")
    assert rc == 2 and len(errors) == 1, errors
    assert errors[0].startswith("error: could not load the text encoder 'bert-base-uncased'")
    assert "hf download bert-base-uncased" in errors[0] and "--text-encoder" in errors[0]
    rc, errors = _offline_train(tmp_path, calvin / "train_store", "--text-encoder", str(bert))
    assert rc == 2 and len(errors) == 1, errors
    assert errors[0].startswith("error: could not load the vision encoder 'openai/clip-vit-base-patch32'")
    assert "--vision-model" in errors[0]


def test_raw_actions_must_fit_the_diffusion_clip_range():
    import numpy as np

    from robobert.policy.normalize import check_raw_action_range

    calvin_like = {"min": np.full(7, -1.0), "max": np.full(7, 1.0)}  # CALVIN's rel_actions
    check_raw_action_range("none", calvin_like, 1.0)
    wide = {"min": np.array([-0.3, -2.5]), "max": np.array([0.2, 0.4])}
    with pytest.raises(ValueError, match="normalization='limits'"):
        check_raw_action_range("none", wide, 1.0)
    check_raw_action_range("limits", wide, 1.0)  # rescaled to [-1, 1] anyway
    check_raw_action_range("none", wide, None)  # no clipping
