"""Grounding-pretrained perception (not in the paper): the connector, the vision encoder and the grounding readout
of a grounding-only training, saved as one file and loaded into a fresh policy (``grounding.pretrained``); the
weights shipped as ``playtable`` know the play table's objects in the unseen scene D."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from robobert.config import ConfigError
from robobert.policy import RoboBERTPolicy
from robobert.policy.checkpoint import CheckpointError
from robobert.policy.configuration import GroundingConfig
from robobert.policy.pretrained_grounding import (MODULES, fit_of, load_pretrained_grounding, read_pretrained_grounding,
                                                  resolve, save_pretrained_grounding)
from robobert.policy.testing import micro_config

torch.set_num_threads(1)
OBJECTS = ("red_block", "button", "switch", "gripper")


def _cfg(bert, **grounding):
    g = GroundingConfig(**{"objects": OBJECTS, "target": "named", "condition": "target+gripper", **grounding})
    return micro_config(text_encoder_path=bert, grounding=g)


def _perception(policy):
    return {k: v.clone() for k, v in policy.state_dict().items() if k.split(".", 1)[0] in MODULES}


@pytest.fixture(scope="module")
def saved(tmp_path_factory, bert):
    torch.manual_seed(1)
    source = RoboBERTPolicy(_cfg(bert))
    path = save_pretrained_grounding(source, tmp_path_factory.mktemp("pre") / "g.safetensors", {"note": "test"})
    return source, path


def test_a_fresh_policy_starts_from_the_saved_perception_and_only_from_it(saved, bert):
    source, path = saved
    torch.manual_seed(2)
    fresh = RoboBERTPolicy(_cfg(bert))
    torch.manual_seed(2)
    started = RoboBERTPolicy(_cfg(bert, pretrained=str(path)))
    want, got = _perception(source), _perception(started)
    assert want.keys() == got.keys() and any(k.startswith("vision.") for k in got)
    assert all(torch.equal(want[k], got[k]) for k in want)
    assert not all(torch.equal(want[k], v) for k, v in _perception(fresh).items()), "the file is not a fresh init"
    # the action head is the fresh policy's own: only the three modules come from the file
    head = {k: v for k, v in started.state_dict().items() if k.startswith("head.")}
    assert all(torch.equal(v, fresh.state_dict()[k]) for k, v in head.items())
    meta = read_pretrained_grounding(path)[1]
    assert meta["fit"] == fit_of(started.config) and meta["provenance"] == {"note": "test"}


def test_a_saved_checkpoint_keeps_its_own_weights_not_the_files(saved, bert, tmp_path):
    _, path = saved
    policy = RoboBERTPolicy(_cfg(bert, pretrained=str(path)))
    with torch.no_grad():
        policy.vision.out.weight.add_(1.0)  # as training moves it
    policy.save_pretrained(tmp_path / "ckpt")
    path.rename(path.with_suffix(".moved"))  # a checkpoint never reads the file again
    try:
        loaded = RoboBERTPolicy.from_pretrained(tmp_path / "ckpt")
    finally:
        path.with_suffix(".moved").rename(path)
    assert torch.equal(loaded.vision.out.weight, policy.vision.out.weight)


def test_weights_for_another_configuration_or_of_a_bad_file_are_refused_by_name(saved, bert, tmp_path):
    _, path = saved
    with pytest.raises(ConfigError, match="objects"):  # the same shapes, another meaning: refused
        RoboBERTPolicy(_cfg(bert, objects=("button", "red_block", "switch", "gripper"), pretrained=str(path)))
    with pytest.raises(ConfigError, match="target"):
        RoboBERTPolicy(_cfg(bert, target="map", pretrained=str(path)))
    with pytest.raises(FileNotFoundError, match="shipped name"):
        resolve(tmp_path / "missing.safetensors")
    pickle = tmp_path / "g.pt"
    torch.save({"w": torch.zeros(2)}, pickle)
    with pytest.raises(CheckpointError, match="pickle"):
        read_pretrained_grounding(pickle)
    bare = tmp_path / "bare.safetensors"
    save_file({"w": torch.zeros(2)}, str(bare))
    with pytest.raises(CheckpointError, match="robobert_grounding"):
        read_pretrained_grounding(bare)
    # NaN weights: refused before anything is copied
    state = load_file(str(path))
    key = next(k for k in state if k.startswith("vision."))
    state[key] = torch.full_like(state[key], float("nan"))
    from safetensors import safe_open
    with safe_open(str(path), framework="pt") as f:
        metadata = f.metadata()
    broken = tmp_path / "nan.safetensors"
    save_file(state, str(broken), metadata=metadata)
    policy = RoboBERTPolicy(_cfg(bert))
    before = _perception(policy)
    with pytest.raises(CheckpointError, match="NaN"):
        load_pretrained_grounding(policy, broken)
    assert all(torch.equal(before[k], v) for k, v in _perception(policy).items())
    with pytest.raises(ConfigError, match="grounding readout"):
        GroundingConfig(pretrained="playtable")  # nothing to load into


def test_export_grounding_writes_what_a_policy_folder_holds(saved, bert, tmp_path):
    source, _ = saved
    source.save_pretrained(tmp_path / "run" / "policy")
    (tmp_path / "run" / "run_config.json").write_text("{}")  # a run folder: its final policy is exported
    out = tmp_path / "exported.safetensors"
    done = subprocess.run([sys.executable, "-m", "robobert.cli", "export-grounding", str(tmp_path / "run"), str(out),
                           "--note", "a grounding-only training"], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    state, meta, _ = read_pretrained_grounding(out)
    assert all(torch.equal(state[k], v) for k, v in _perception(source).items())
    assert meta["provenance"]["note"] == "a grounding-only training"
    bad = subprocess.run([sys.executable, "-m", "robobert.cli", "export-grounding", str(tmp_path / "nothing"),
                          str(out)], capture_output=True, text=True)
    assert bad.returncode == 2 and "nothing" in bad.stderr


def test_the_shipped_playtable_weights_find_the_button_and_the_switch_in_the_unseen_scene_d():
    """The quickstart's policy starts from ``playtable``: on frames of scene D (which its grounding-only training
    never saw), in D's own layout and look, its readout puts the button and the switch within 4 px (at 96 px) of
    where the simulator projects them, in the median."""
    from robobert.quickstart import QuickstartConfig
    from robobert.sim.grounding_frames import GroundingFramesConfig, render_shard
    from robobert.task_model import OBJECTS as NAMES

    assert QuickstartConfig().pretrained_grounding == "playtable"
    from robobert.policy import make_preset

    tiny = make_preset("tiny", n_obs_steps=1)
    cfg = tiny.replace(grounding=tiny.grounding.replace(condition="target+gripper", target="named",
                                                        pretrained="playtable"))
    policy = RoboBERTPolicy(cfg).eval()
    frames = render_shard(GroundingFramesConfig(scenes=["D"], frames=6, fixture_jitter=0.0, fixture_swap=0.0,
                                                random_colours=0.0, seed=5), 0)
    images = {cam: torch.from_numpy(frames[cam])[:, None] for cam in cfg.cameras}
    with torch.no_grad():
        queries, mask = policy.connector(*policy.encode_instructions(["push the button"] * 6))
        tokens = policy.encode_images(images, policy.vision_film(queries, mask))
        xy = policy.grounding.locate(tokens, (queries, mask))["rgb_static"][:, 0, :-1].numpy() * 96.0
    labels = frames["labels_rgb_static"]
    for name in ("button", "switch"):
        k = NAMES.index(name)
        seen = labels[:, k, 2] == 1  # the arm, posed at random, may hide one
        assert seen.sum() >= 4, f"the {name} is in view"
        error = np.median(np.linalg.norm(xy[seen, k] - labels[seen, k, :2], axis=-1))
        assert error <= 4.0, f"{name}: median {error:.1f} px"
    # a from-scratch policy of the same configuration is nowhere near: the weights, not the test, find them
    scratch = RoboBERTPolicy(tiny.replace(grounding=cfg.grounding.replace(pretrained=None))).eval()
    with torch.no_grad():
        q, m = scratch.connector(*scratch.encode_instructions(["push the button"] * 6))
        t = scratch.encode_images(images, scratch.vision_film(q, m))
        far = scratch.grounding.locate(t, (q, m))["rgb_static"][:, 0, :-1].numpy() * 96.0
    k = NAMES.index("switch")
    seen = labels[:, k, 2] == 1
    assert np.median(np.linalg.norm(far[seen, k] - labels[seen, k, :2], axis=-1)) > 8.0
    assert json.loads(json.dumps(fit_of(cfg))) == read_pretrained_grounding("playtable")[1]["fit"]


def test_a_training_run_starts_its_fresh_policy_from_the_file_and_records_it(saved, bert, tmp_path):
    from robobert.train import train
    from robobert.train.testing import micro_run_config, micro_setup

    source, path = saved
    setup = micro_setup(tmp_path / "setup", n_episodes=2, frames_per_episode=24)
    run = micro_run_config(setup, tmp_path / "run", recipe="stage1", steps=1, checkpoint_every=1, lr=1e-9)
    run = run.replace(policy=_cfg(bert, pretrained=str(path)))
    assert train(run, progress=False).completed
    trained = RoboBERTPolicy.from_pretrained(tmp_path / "run" / "policy")
    want = _perception(source)
    assert all(torch.allclose(want[k], v, atol=1e-6) for k, v in _perception(trained).items())
    saved_cfg = json.loads((tmp_path / "run" / "run_config.json").read_text())
    assert saved_cfg["policy"]["grounding"]["pretrained"] == str(path)


def test_stage1_freezes_a_pretrained_cnn_but_its_last_block_and_one_step_leaves_those_blocks_alone(saved, bert):
    """As the paper's stage 1 keeps its pretrained CLIP frozen but for the last block, a CNN that starts from
    grounding-pretrained weights keeps its leading blocks: they do not move in a training step, while the last
    block, the FiLM maps and the readout do; stage 2 trains all of it. A CNN learnt from scratch trains whole."""
    from robobert.policy.freezing import Freezing

    _, path = saved
    policy = RoboBERTPolicy(_cfg(bert, pretrained=str(path)))
    policy.freeze(Freezing(vision="leading"))
    *leading, last = policy.vision.blocks
    assert leading and not any(p.requires_grad for b in leading for p in b.parameters())
    assert all(p.requires_grad for p in last.parameters())
    before = {k: v.clone() for k, v in policy.vision.state_dict().items()}
    pixels = torch.rand(2, 3, 32, 32)
    film = None if policy.vision.film is None else torch.randn(2, policy.vision.film[0].in_features)
    opt = torch.optim.SGD(policy.trainable_parameters(), lr=0.1)
    policy.vision(pixels, film).square().mean().backward()
    opt.step()
    after = policy.vision.state_dict()
    moved = {k for k in before if not torch.equal(before[k], after[k])}
    assert moved and all(k.startswith(("blocks.1.", "film.", "out.")) for k in moved), moved
    assert any(k.startswith("blocks.1.") for k in moved)
    policy.freeze(Freezing())
    assert all(p.requires_grad for p in policy.vision.parameters())
    scratch = RoboBERTPolicy(_cfg(bert))
    scratch.freeze(Freezing(vision="leading"))
    assert all(p.requires_grad for p in scratch.vision.parameters())
