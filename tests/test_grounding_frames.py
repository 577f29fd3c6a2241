"""Grounding frames (not in the paper): labelled still frames of the play table in random fixture layouts,
rendered without an expert, and the grounding loss trained on them beside the action batches."""

from __future__ import annotations

import csv
import json
import os

import numpy as np
import pytest
import torch

from robobert.config import ConfigError
from robobert.data import convert
from robobert.data.grounding_frames import GroundingFrames, GroundingFrameSampler, instructions_by_object
from robobert.data.language import LanguagePool
from robobert.data.sources import DataError
from robobert.policy.configuration import GroundingConfig
from robobert.sim import grounding_frames as gf
from robobert.sim.recorder import CollectConfig, collect
from robobert.sim.scenes import get_scene
from robobert.task_model import OBJECTS
from robobert.train import train
from robobert.train.testing import micro_run_config, micro_setup

from pixels import reddish

torch.set_num_threads(1)
SIZE = (48, 48)


def _cfg(**kw):
    base = dict(scenes=["A", "B"], frames=5, static_size=SIZE, gripper_size=(32, 32), seed=3)
    return gf.GroundingFramesConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    root = tmp_path_factory.mktemp("frames")
    mp = pytest.MonkeyPatch()
    mp.setattr(gf, "SHARD_FRAMES", 3)  # two shards
    try:
        yield gf.render_grounding_frames(_cfg(frames=24, fixture_swap=1.0, random_colours=0.0), root / "gf",
                                         progress=False)
    finally:
        mp.undo()


def test_labels_follow_the_moved_fixtures(frames):
    """With the button and the switch traded in every frame, the button's label still sits on its red cap
    (occlusion by the arm is not tested, so most frames, not all) and the switch's never does."""
    assert len(frames) == 24 and frames.sizes == {"rgb_static": SIZE, "rgb_gripper": (32, 32)}
    button, switch = OBJECTS.index("button"), OBJECTS.index("switch")
    on_cap, on_switch, seen = 0, 0, 0
    for i in range(len(frames)):
        img, lab = np.asarray(frames.images["rgb_static"][i]), frames.labels["rgb_static"][i]
        if not (lab[button, 2] == 1.0 and lab[switch, 2] == 1.0):  # the arm hides one of them
            continue
        patch = lambda k: img[int(lab[k, 1]) - 1: int(lab[k, 1]) + 2, int(lab[k, 0]) - 1: int(lab[k, 0]) + 2]
        on_cap += any(reddish(px) for px in patch(button).reshape(-1, 3))
        on_switch += any(reddish(px) for px in patch(switch).reshape(-1, 3))
        seen += 1
    assert seen >= 0.75 * len(frames), seen  # the static camera sees both fixtures in most frames
    assert on_cap >= 0.75 * seen, (on_cap, seen)
    assert on_switch <= 0.1 * seen, (on_switch, seen)
    scenes = np.asarray(np.load(frames.root / "scene.npy"))
    assert sorted(set(scenes.tolist())) == [0, 1]  # frames alternate between the scenes given


def test_layouts_vary_from_frame_to_frame(frames):
    button = OBJECTS.index("button")
    xs = frames.labels["rgb_static"][:, button, 0]
    assert np.ptp(xs[::2]) > 4.0  # the same scene, its button moved by the jitter (pixels at 48 px)


def test_lights_apart_moves_the_led_away_from_its_button(tmp_path):
    """``lights_apart``: the LED's label no longer keeps one offset from the button's (it does without)."""
    button, led = OBJECTS.index("button"), OBJECTS.index("led")
    spread = {}
    for apart in (False, True):
        out = gf.render_grounding_frames(_cfg(scenes=["A"], frames=8, fixture_swap=0.0, random_colours=0.0,
                                              lights_apart=apart), tmp_path / str(apart), progress=False)
        labels = out.labels["rgb_static"]
        both = (labels[:, button, 2] == 1.0) & (labels[:, led, 2] == 1.0)
        assert both.sum() >= 5
        offset = labels[both][:, led, :2] - labels[both][:, button, :2]
        spread[apart] = float(offset.std(axis=0).max())
    assert spread[False] < 1.5 and spread[True] > 3.0, spread  # pixels at 48 px


def test_an_interrupted_render_resumes_from_its_shards(tmp_path, monkeypatch):
    monkeypatch.setattr(gf, "SHARD_FRAMES", 3)
    cfg = _cfg(frames=5)
    partial = tmp_path / "gf.partial"
    gf._prepare_partial(partial, cfg)
    gf._work((cfg.to_dict(), 0, str(partial)))  # the first shard finished before the interruption
    first = gf._shard_path(partial, 0)
    stamp = first.stat().st_mtime_ns
    os.utime(first, ns=(stamp - 10**9, stamp - 10**9))
    calls = []
    real = gf.render_shard
    monkeypatch.setattr(gf, "render_shard", lambda c, s: calls.append(s) or real(c, s))
    resumed = gf.render_grounding_frames(cfg, tmp_path / "gf", progress=False)
    assert calls == [1] and not partial.exists()
    fresh = gf.render_grounding_frames(cfg, tmp_path / "fresh", progress=False)
    for cam in fresh.cameras:  # each shard has its own seed: resuming renders the same frames
        assert np.array_equal(resumed.images[cam], fresh.images[cam])
        assert np.array_equal(resumed.labels[cam], fresh.labels[cam])
    assert gf.render_grounding_frames(cfg, tmp_path / "gf", progress=False).config == cfg.to_dict()  # kept


def test_bad_folders_are_refused_and_kept(tmp_path, monkeypatch):
    monkeypatch.setattr(gf, "SHARD_FRAMES", 3)
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="does not hold grounding frames"):
        gf.render_grounding_frames(_cfg(), other, progress=False)
    assert (other / "notes.txt").read_text() == "mine"
    stranger = tmp_path / "x.partial"
    stranger.mkdir()
    with pytest.raises(FileExistsError, match="not left by robobert"):
        gf.render_grounding_frames(_cfg(), tmp_path / "x", progress=False)
    gf._prepare_partial(tmp_path / "y.partial", _cfg(seed=9))
    with pytest.raises(ValueError, match="other settings"):
        gf.render_grounding_frames(_cfg(), tmp_path / "y", progress=False)
    done = gf.render_grounding_frames(_cfg(frames=2), tmp_path / "z", progress=False)
    with pytest.raises(FileExistsError, match="other settings"):
        gf.render_grounding_frames(_cfg(frames=3), tmp_path / "z", progress=False)
    assert len(GroundingFrames(done.root)) == 2
    np.save(done.root / "labels_rgb_static.npy", np.zeros((2, 3, 3), np.float32))
    with pytest.raises(DataError, match="labels_rgb_static.npy"):
        GroundingFrames(done.root)
    with pytest.raises(DataError, match="no manifest.json"):
        GroundingFrames(tmp_path)
    with pytest.raises(ValueError, match="fixture_swap"):
        _cfg(fixture_swap=2.0)


def test_batches_name_an_object_in_view_and_are_a_function_of_the_step(frames):
    pool = LanguagePool([("turn_on_led", "press the button"), ("open_drawer", "pull the drawer"),
                         ("stack_block", "stack the blocks")], mode="natural")
    named = instructions_by_object(pool)
    assert named == {OBJECTS.index("button"): ["press the button"],
                     OBJECTS.index("drawer_handle"): ["pull the drawer"]}
    sampler = GroundingFrameSampler(frames, 6, named, ("rgb_static", "rgb_gripper"), {"rgb_static": 24}, seed=1)
    a, b, c = sampler(5, 0, 0), sampler(5, 0, 0), sampler(6, 0, 0)
    assert torch.equal(a["images"]["rgb_static"], b["images"]["rgb_static"]) and a["instruction"] == b["instruction"]
    assert not torch.equal(a["images"]["rgb_static"], c["images"]["rgb_static"])
    assert a["images"]["rgb_static"].shape == (6, 1, 24, 24, 3)  # resized as the training windows are
    assert a["images"]["rgb_gripper"].shape == (6, 1, 32, 32, 3)
    assert a["object_labels"]["rgb_static"].shape == (6, 1, len(OBJECTS), 3)
    assert float(a["object_labels"]["rgb_static"][..., :2].max()) <= 24.0  # labels scaled with the pixels
    for sentence, k in zip(a["instruction"], a["target_object"].tolist()):
        assert named[k] == [sentence]
    with pytest.raises(DataError, match="frames are"):
        frames.check_matches(OBJECTS, {"rgb_static": (96, 96)})


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    root = tmp_path_factory.mktemp("gstore")
    base = micro_setup(root / "micro", n_episodes=2, frames_per_episode=30)
    rec = collect(CollectConfig(out=str(root / "rec"), scenes=["A"], tasks=["turn_on_led", "open_drawer"],
                                episodes_per_task=1, static_size=(32, 32), gripper_size=(32, 32), max_steps=150),
                  progress=False)
    labelled = convert(rec, root / "store", progress=False)
    folder = gf.render_grounding_frames(_cfg(frames=8, static_size=(32, 32)), root / "gf", progress=False)
    return base, labelled.path, folder.root


def _run_config(store, out, frames=None, **train):
    base, labelled, _ = store
    cfg = micro_run_config(base, out, recipe="stage1", steps=3, checkpoint_every=3, **train)
    policy = cfg.policy.replace(grounding=GroundingConfig(objects=OBJECTS), proprio_dim=0)
    data = cfg.data.replace(path=str(labelled), use_proprio=False, grounding_frames=frames)
    return cfg.replace(policy=policy, data=data)


def test_training_adds_the_frames_grounding_loss(store, tmp_path):
    _, _, folder = store
    cfg = _run_config(store, tmp_path / "run", frames=str(folder), grounding_weight=0.5, grounding_frames=4)
    assert train(cfg, progress=False).completed
    with open(tmp_path / "run" / "stage1" / "metrics.csv") as f:
        rows = [r for r in csv.DictReader(f) if r.get("train/loss")]
    last = rows[-1]
    assert float(last["train/grounding_frames"]) > 0
    want = float(last["train/action"]) + 0.5 * (float(last["train/grounding"]) + float(last["train/grounding_frames"]))
    assert float(last["train/loss"]) == pytest.approx(want, rel=1e-5)
    saved = json.loads((tmp_path / "run" / "run_config.json").read_text())
    assert saved["data"]["grounding_frames"] == str(folder) and saved["stage1"]["train"]["grounding_frames"] == 4


def test_frames_need_a_folder_a_head_and_matching_sizes(store, tmp_path, monkeypatch):
    _, _, folder = store
    with pytest.raises(ConfigError, match="needs data.grounding_frames"):
        train(_run_config(store, tmp_path / "a", grounding_weight=0.5, grounding_frames=4), progress=False)
    with pytest.raises(ConfigError, match="grounding_weight > 0"):
        _run_config(store, tmp_path / "b", frames=str(folder), grounding_frames=4)
    cfg = _run_config(store, tmp_path / "c", frames=str(folder), grounding_weight=0.5, grounding_frames=4)
    with pytest.raises(ConfigError, match="grounding head"):
        train(cfg.replace(policy=cfg.policy.replace(grounding=GroundingConfig())), progress=False)
    small = gf.render_grounding_frames(_cfg(frames=2, static_size=(40, 40)), tmp_path / "small", progress=False)
    with pytest.raises(ConfigError, match="frames are"):
        train(_run_config(store, tmp_path / "d", frames=str(small.root), grounding_weight=0.5, grounding_frames=4),
              progress=False)


def test_the_cli_renders_frames_and_train_draws_them(store, tmp_path, capsys):
    from robobert.cli import main
    from robobert.train.commands import build_run_config
    import argparse

    out = tmp_path / "gf"
    rc = main(["grounding-frames", str(out), "--scenes", "C", "--frames", "2", "--static-size", "32",
               "--gripper-size", "32", "--fixture-jitter", "0.05", "--fixture-swap", "0"])
    assert rc == 0, capsys.readouterr().err
    made = GroundingFrames(out)
    assert len(made) == 2 and made.config["scenes"] == ["C"] and made.config["fixture_jitter"] == 0.05
    assert main(["grounding-frames", str(out), "--frames", "2", "--fixture-swap", "3"]) == 2
    assert "fixture_swap" in capsys.readouterr().err
    _, labelled, _ = store
    parser = argparse.ArgumentParser()
    from robobert.train.commands import register

    register(parser.add_subparsers())
    args = parser.parse_args(["train", "--data", str(labelled), "--out", str(tmp_path / "run"), "--grounding-weight",
                              "0.2", "--grounding-frames", str(out), "--steps", "2"])
    cfg = build_run_config(args)
    assert cfg.data.grounding_frames == str(out)
    assert all(cfg.stage(s).train.grounding_frames == 16 for s in ("stage1", "stage2", "direct"))


def test_a_label_the_arm_hides_is_not_in_view_but_the_gripper_is_the_arm():
    ids = np.full((10, 10), 4, np.int32)
    ids[2:5, 6:9] = 1  # the arm (body 1) covers these pixels
    labels = np.tile(np.array([[1.0, 1.0, 1.0]], np.float32), (len(OBJECTS), 1))
    labels[:5] = [[7.5, 3.2, 1.0], [1.0, 1.0, 1.0], [7.0, 3.0, 0.0], [0.0, 0.0, -1.0], [9.99, 9.99, 1.0]]
    gripper = OBJECTS.index("gripper")
    labels[gripper] = [7.5, 3.2, 1.0]
    gf.hide_behind_arm(labels, ids, robot=1)
    assert labels[:5, 2].tolist() == [0.0, 1.0, 0.0, -1.0, 1.0] and labels[gripper, 2] == 1.0


def test_rendered_labels_in_view_never_sit_on_the_arm():
    """The frames' own masks: every label marked in view shows something other than the arm."""
    from robobert.sim.env import PlayTableEnv

    rng = np.random.default_rng(5)
    sizes = {"rgb_static": SIZE, "rgb_gripper": (32, 32)}
    with PlayTableEnv("A", static_size=SIZE, gripper_size=(32, 32)) as env:
        hidden = 0
        for _ in range(12):
            _, labels = gf.random_frame(env, get_scene("A"), rng, 0.1, 0.5, sizes)
            masks = env.cameras.with_masks(*env.arm.hand_pose())
            for cam, (_, ids) in masks.items():
                for name, (x, y, state) in zip(OBJECTS, labels[cam]):
                    if state == 1.0 and name != "gripper":
                        assert ids[min(int(y), ids.shape[0] - 1), min(int(x), ids.shape[1] - 1)] != env.handles.robot
            hidden += int((labels["rgb_static"][:, 2] == 0).sum())
    assert hidden < 12 * 9 / 2  # most objects stay in view of the static camera


def test_mirrored_frames_carry_mirrored_labels(frames):
    named = {OBJECTS.index("button"): ["press the button"]}
    cams = ("rgb_static", "rgb_gripper")
    plain = GroundingFrameSampler(frames, 5, named, cams, seed=2)(0)
    flipped = GroundingFrameSampler(frames, 5, named, cams, seed=2, mirror=1.0)(0)
    for cam in cams:
        w = frames.sizes[cam][1]
        assert torch.equal(flipped["images"][cam], plain["images"][cam].flip(3))
        a, b = plain["object_labels"][cam], flipped["object_labels"][cam]
        known = a[..., 2] != -1
        assert torch.allclose(b[..., 0][known], w - a[..., 0][known]) and torch.equal(a[..., 1:], b[..., 1:])
    half = GroundingFrameSampler(frames, 200, named, cams, seed=2, mirror=0.5)(0)
    raw = GroundingFrameSampler(frames, 200, named, cams, seed=2)(0)
    same = (half["images"]["rgb_static"] == raw["images"]["rgb_static"]).flatten(1).all(1)
    assert 60 < int(same.sum()) < 140  # about half are shown in the mirror
