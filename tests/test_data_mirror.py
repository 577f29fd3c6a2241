"""The mirror augmentation: flipped images, mirrored actions and tasks, and that a flip is the play
table's mirror view (cameras and hand rotations checked with PyBullet)."""

import dataclasses

import numpy as np
import pybullet as p
import pytest
import torch

from robobert.config import ConfigError
from robobert.data import AugmentConfig, DataConfig, WindowShape, build_datasets, convert, make_calvin_dataset
from robobert.data.datasets import make_pool
from robobert.data.mirror import (MIRROR_ACTION_SIGNS, mirror_actions, mirror_images, mirror_task,
                                  mirror_task_map, mirrored_stats)
from robobert.data.synthetic import SyntheticSpec
from robobert.data.windows import WindowDataset

SPEC = SyntheticSpec(n_episodes=6, frames_per_episode=30, window=12, stride=10, static_size=20,
                     gripper_size=10, scenes=("A", "B", "C"))
M = np.diag([-1.0, 1.0, 1.0])  # the mirror x -> -x
D = np.diag([1.0, -1.0, 1.0])  # the two fingers swapped


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    root = tmp_path_factory.mktemp("mirror")
    return convert(make_calvin_dataset(root / "training", SPEC), root / "store", progress=False)


def _dataset(store, prob, language="natural"):
    """Windows of the store where half the slider-left annotations are relabelled slider-right."""
    anns = []
    for i, a in enumerate(store.annotations):
        if a.task == "move_slider_left" and i % 2:
            a = dataclasses.replace(a, task="move_slider_right", sentence="push the door to the right")
        anns.append(a)
    assert {"move_slider_left", "move_slider_right"} <= {a.task for a in anns}
    return WindowDataset(store, anns, make_pool(anns, language, ()), cameras=("rgb_static", "rgb_gripper"),
                         n_obs_steps=2, horizon=8, use_proprio=False, mirror_prob=prob)


def test_task_names_swap_sides():
    assert mirror_task("push_red_block_left") == "push_red_block_right"
    assert mirror_task("rotate_blue_block_right") == "rotate_blue_block_left"
    assert mirror_task("move_slider_left") == "move_slider_right"
    assert mirror_task("open_drawer") == "open_drawer"
    assert mirror_task("lift_red_block_slider") == "lift_red_block_slider"
    assert mirror_task("bright_light") == "bright_light"  # whole words only
    m = mirror_task_map(["push_red_block_left", "open_drawer", "move_slider_left", "move_slider_right"])
    assert m == {"move_slider_left": "move_slider_right", "move_slider_right": "move_slider_left",
                 "open_drawer": "open_drawer"}  # push left has no right in the data: never mirrored


def test_images_and_actions_of_a_mirrored_sample(store):
    plain, mirrored = _dataset(store, 0.0), _dataset(store, 1.0)
    seen = set()
    for i in range(0, len(plain), 7):
        torch.manual_seed(i)
        a = plain[i]
        torch.manual_seed(i)
        b = mirrored[i]
        if a["task"] not in mirrored.mirror_tasks:  # lift_red_block_table etc. are their own mirror
            continue
        seen.add(a["task"])
        assert b["task"] == mirror_task(a["task"])
        assert b["instruction"] in mirrored.pool[b["task"]]
        for cam in ("rgb_static", "rgb_gripper"):
            np.testing.assert_array_equal(b["images"][cam].numpy(), a["images"][cam].numpy()[:, :, ::-1])
        np.testing.assert_allclose(b["actions"].numpy(), a["actions"].numpy() * np.float32(MIRROR_ACTION_SIGNS))
        assert torch.equal(a["action_is_pad"], b["action_is_pad"])
    assert {"move_slider_left", "move_slider_right", "open_drawer"} <= seen
    right = [i for i in range(len(plain)) if plain.annotations[int(plain.index[i, 0])].task == "move_slider_right"]
    torch.manual_seed(0)
    sample = mirrored[right[0]]
    assert sample["task"] == "move_slider_left" and sample["instruction"] in mirrored.pool["move_slider_left"]


def test_mirror_probability_is_respected(store):
    ds = _dataset(store, 0.5)
    torch.manual_seed(0)
    pairs = [i for i in range(len(ds)) if ds.annotations[int(ds.index[i, 0])].task == "move_slider_left"]
    tasks = [ds[pairs[k % len(pairs)]]["task"] for k in range(300)]
    share = tasks.count("move_slider_right") / len(tasks)
    assert 0.4 < share < 0.6
    with pytest.raises(ValueError, match="mirror_prob"):
        _dataset(store, 1.5)


def test_mirror_is_off_by_default_and_leaves_the_random_stream_alone(store):
    cfg = DataConfig(path=str(store.path), use_proprio=False, val_fraction=0.0)
    windows = WindowShape(cameras=("rgb_static", "rgb_gripper"), n_obs_steps=2, horizon=16)
    base, _ = build_datasets(cfg, windows, language="natural")
    assert base.mirror_prob == 0.0 and base.mirror_tasks == {}
    on, _ = build_datasets(cfg.replace(augment=AugmentConfig(mirror=True, mirror_prob=1.0)), windows, language="natural")
    assert on.mirror_prob == 1.0 and on.mirror_tasks["open_drawer"] == "open_drawer"
    torch.manual_seed(3)
    x = [base[i]["instruction"] for i in range(20)]
    torch.manual_seed(3)
    y = [base[i]["instruction"] for i in range(20)]
    assert x == y


def test_action_limits_cover_both_sides():
    stats = {"min": np.array([-1.0, -0.5, 0.0]), "max": np.array([0.25, 1.0, 2.0]),
             "mean": np.array([0.2, 0.1, 1.0]), "std": np.array([0.3, 0.4, 0.5])}
    out = mirrored_stats(stats, (-1.0, 1.0, -1.0), prob=1.0)
    np.testing.assert_allclose(out["min"], [-1.0, -0.5, -2.0])
    np.testing.assert_allclose(out["max"], [1.0, 1.0, 2.0])
    np.testing.assert_allclose(out["mean"], [-0.2, 0.1, -1.0], atol=1e-7)
    np.testing.assert_allclose(out["std"], [0.3, 0.4, 0.5], atol=1e-6)
    rng = np.random.default_rng(0)  # the mixture's moments: half the samples mirrored
    x = rng.normal([0.2, 0.1, 1.0], [0.3, 0.4, 0.5], size=(200_000, 3))
    flip = rng.random(len(x)) < 0.5
    mixed = np.where(flip[:, None], x * np.array([-1.0, 1.0, -1.0]), x)
    half = mirrored_stats({"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0)},
                          (-1.0, 1.0, -1.0), prob=0.5)
    np.testing.assert_allclose(half["mean"], mixed.mean(0), atol=0.01)
    np.testing.assert_allclose(half["std"], mixed.std(0), atol=0.01)
    with pytest.raises(ValueError, match="signs"):
        mirror_actions(np.zeros((4, 6), np.float32))
    with pytest.raises(ValueError, match=r"\(To, H, W, C\)"):
        mirror_images(np.zeros((8, 8, 3), np.uint8))


def test_a_mirror_with_proprio_is_refused(store):
    cfg = DataConfig(path=str(store.path), use_proprio=True, augment=AugmentConfig(mirror=True))
    with pytest.raises(ValueError, match="proprioception"):
        build_datasets(cfg, WindowShape(cameras=("rgb_static", "rgb_gripper"), n_obs_steps=2, horizon=16))
    with pytest.raises(ConfigError, match="mirror_prob"):
        AugmentConfig(mirror_prob=-0.1)
    with pytest.raises(ConfigError, match="mirror_action_signs"):
        AugmentConfig(mirror_action_signs=(1.0, 0.5))
    assert AugmentConfig.none().mirror is False


def _project(view, proj, point):
    """Normalised device coordinates (x right, y up) of a world point through PyBullet's matrices."""
    v = np.array(view).reshape(4, 4).T @ np.append(point, 1.0)
    c = np.array(proj).reshape(4, 4).T @ v
    return c[:2] / c[3]


def test_a_flip_is_the_mirror_view_of_both_cameras():
    from robobert.sim import PlayTableEnv

    rng = np.random.default_rng(0)
    points = np.column_stack([rng.uniform(-0.5, 0.5, 50), rng.uniform(0.1, 0.8, 50), rng.uniform(0.0, 0.3, 50)])
    with PlayTableEnv("A", seed=0, render=False) as env:
        cams = env.cameras
        for q in points:  # the static camera stands on the mirror plane: mirrored point -> flipped pixel
            a, b = _project(cams._static_view, cams._static_proj, q), _project(cams._static_view, cams._static_proj, M @ q)
            np.testing.assert_allclose(b, [-a[0], a[1]], atol=1e-9)
        env.reset()
        for _ in range(10):
            env.step(np.array([0.6, 0.3, -0.2, 0.0, 0.0, 0.7, 1.0]))
        pos, rot = env.arm.hand_pose()
        view = cams.gripper_view(pos, rot)
        mirrored_view = cams.gripper_view(M @ pos, M @ rot @ D)  # the mirrored hand, fingers swapped
        hand = pos + 0.25 * rot[:, 2]
        for q in hand + rng.normal(0.0, 0.05, (30, 3)):
            a, b = _project(view, cams._gripper_proj, q), _project(mirrored_view, cams._gripper_proj, M @ q)
            np.testing.assert_allclose(b, [-a[0], a[1]], atol=1e-6)


def _matrix(euler):
    return np.array(p.getMatrixFromQuaternion(p.getQuaternionFromEuler(euler))).reshape(3, 3)


def _euler(matrix):
    """XYZ Euler angles of a rotation matrix (PyBullet's convention), through a quaternion."""
    w = np.sqrt(max(1.0 + np.trace(matrix), 1e-12)) / 2.0
    if w > 1e-3:
        q = [(matrix[2, 1] - matrix[1, 2]) / (4 * w), (matrix[0, 2] - matrix[2, 0]) / (4 * w),
             (matrix[1, 0] - matrix[0, 1]) / (4 * w), w]
    else:  # a half turn: the axis from the diagonal
        axis = np.sqrt(np.maximum((np.diag(matrix) + 1.0) / 2.0, 0.0))
        k = int(np.argmax(axis))
        axis = matrix[:, k] / (2 * axis[k]) if axis[k] > 0 else axis
        axis[k] = np.sqrt((matrix[k, k] + 1.0) / 2.0)
        q = [*axis, 0.0]
    return np.array(p.getEulerFromQuaternion(q))


def test_euler_increments_of_the_mirrored_hand_follow_the_signs():
    rng = np.random.default_rng(1)
    signs = np.array(MIRROR_ACTION_SIGNS[3:6])
    for _ in range(20):  # near the top-down grasp the play table's experts and CALVIN use
        e = np.array([np.pi + rng.normal(0, 0.1), rng.normal(0, 0.1), rng.uniform(-1.5, 1.5)])
        delta = rng.normal(0, 0.02, 3)
        before, after = _euler(M @ _matrix(e) @ D), _euler(M @ _matrix(e + delta) @ D)
        got = (after - before + np.pi) % (2 * np.pi) - np.pi
        np.testing.assert_allclose(got, signs * delta, atol=2e-3)


def test_train_command_line_switches_the_mirror_on(tmp_path):
    import argparse

    from robobert.train.commands import build_run_config, register

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    args = parser.parse_args(["train", "--out", str(tmp_path), "--data", str(tmp_path), "--mirror"])
    aug = build_run_config(args).data.augment
    assert aug.mirror and aug.mirror_prob == 0.5
    args = parser.parse_args(["train", "--out", str(tmp_path), "--data", str(tmp_path), "--mirror", "0.25"])
    assert build_run_config(args).data.augment.mirror_prob == 0.25
    args = parser.parse_args(["train", "--out", str(tmp_path), "--data", str(tmp_path)])
    assert not build_run_config(args).data.augment.mirror
