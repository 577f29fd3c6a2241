"""The play table's CALVIN interface: observations, action parsing and scaling, resets, still robot."""

import numpy as np
import pytest

from robobert.sim import ActionError, PlayTableEnv
from robobert.sim.env import ORN_SCALE, POS_SCALE
from robobert.sim.oracle import TaskOracle


@pytest.fixture(scope="module")
def env():
    e = PlayTableEnv("A", seed=0)
    yield e
    e.close()


def test_observation_layout(env):
    obs = env.reset()
    assert obs["rgb_obs"]["rgb_static"].shape == (200, 200, 3)
    assert obs["rgb_obs"]["rgb_gripper"].shape == (84, 84, 3)
    assert obs["rgb_obs"]["rgb_static"].dtype == np.uint8
    assert obs["robot_obs"].shape == (15,) and obs["robot_obs"].dtype == np.float32
    assert obs["scene_obs"].shape == (24,) and obs["scene_obs"].dtype == np.float32
    # the images show something (not a blank frame)
    assert obs["rgb_obs"]["rgb_static"].std() > 10
    # robot_obs: gripper width of an open gripper, gripper action +1
    assert abs(obs["robot_obs"][6] - 0.08) < 0.005 and obs["robot_obs"][14] == 1.0


def test_configurable_sizes_and_depth():
    with PlayTableEnv("B", seed=0, static_size=(64, 96), gripper_size=(32, 32), depth=True) as e:
        obs = e.reset()
        assert obs["rgb_obs"]["rgb_static"].shape == (64, 96, 3)
        assert obs["rgb_obs"]["rgb_gripper"].shape == (32, 32, 3)
        depth = obs["depth_obs"]["depth_static"]
        assert depth.shape == (64, 96) and depth.dtype == np.float32
        assert 0.3 < float(np.median(depth)) < 3.0  # metres from camera to table


@pytest.mark.parametrize("bad, words", [
    (np.zeros(6), "shape (7,)"),
    (np.zeros(8), "shape (7,)"),
    (np.array([0, 0, np.nan, 0, 0, 0, 1.0]), "NaN"),
    (np.array([0, 0, 0, 0, 0, 0, 0.5]), "exactly -1"),
    (np.array([0, 0, 0, 0, 0, 0, 0.0]), "exactly -1"),
    ("left", "7-vector"),
    (((0, 0.3), (np.pi, 0, 0), 1), "3-d position"),
    (((0, 0.3, 0.2), (np.pi, 0, 0), 0.2), "exactly -1"),
])
def test_bad_actions_give_clear_errors(env, bad, words):
    with pytest.raises(ActionError, match=words.replace("(", r"\(").replace(")", r"\)")):
        env.step(bad)


def test_relative_action_scaling_and_tracking(env):
    env.reset()
    target0 = env.target_pos.copy()
    euler0 = env.target_euler.copy()
    for _ in range(10):
        env.step(np.array([0.5, -0.25, 0.0, 0, 0, 0.4, 1.0]))
    np.testing.assert_allclose(env.target_pos - target0, [10 * 0.5 * POS_SCALE, -10 * 0.25 * POS_SCALE, 0], atol=1e-9)
    assert abs(env.target_euler[2] - euler0[2] - 10 * 0.4 * ORN_SCALE) < 1e-9
    for _ in range(15):
        obs, _, _, _ = env.step(np.array([0, 0, 0, 0, 0, 0, 1.0]))
    # the real TCP follows the target (IK + joint control)
    np.testing.assert_allclose(obs["robot_obs"][:3], env.target_pos, atol=0.01)
    assert abs(obs["robot_obs"][5] - env.target_euler[2]) < 0.05
    # out-of-range relative actions are clipped to [-1, 1]
    before = env.target_pos.copy()
    env.step(np.array([5.0, 0, 0, 0, 0, 0, 1.0]))
    assert abs(env.target_pos[0] - before[0] - POS_SCALE) < 1e-9


def test_absolute_action_and_gripper(env):
    env.reset()
    goal = np.array([0.1, 0.35, 0.2])
    for _ in range(30):
        obs, _, _, _ = env.step((goal, (np.pi, 0.0, np.pi / 2), -1))
    np.testing.assert_allclose(obs["robot_obs"][:3], goal, atol=0.01)
    assert obs["robot_obs"][6] < 0.005  # fingers closed
    assert obs["robot_obs"][14] == -1.0


def test_reset_to_recorded_observation_round_trips(env):
    obs = env.reset()
    for _ in range(5):
        obs, _, _, _ = env.step(np.array([0.5, 0.5, -0.3, 0, 0, 0.2, -1.0]))
    robot_obs, scene_obs = obs["robot_obs"].copy(), obs["scene_obs"].copy()
    env.reset()  # somewhere else
    again = env.reset(robot_obs=robot_obs, scene_obs=scene_obs)
    np.testing.assert_allclose(again["scene_obs"], scene_obs, atol=1e-4)
    np.testing.assert_allclose(again["robot_obs"][7:14], robot_obs[7:14], atol=1e-5)
    np.testing.assert_allclose(env.target_pos, robot_obs[:3], atol=1e-6)
    with pytest.raises(ValueError, match="scene_obs must be 24"):
        env.reset(scene_obs=np.zeros(23))
    with pytest.raises(ValueError, match="robot_obs must be 15"):
        env.reset(robot_obs=np.full(15, np.nan))


@pytest.mark.parametrize("scene", ["A", "D"])
def test_still_robot_fires_no_task(scene):
    oracle = TaskOracle()
    with PlayTableEnv(scene, seed=3, render=False) as e:
        for _ in range(3):
            e.reset()
            start = e.get_info()
            for _ in range(45):
                _, _, _, info = e.step(np.array([0, 0, 0, 0, 0, 0, 1.0]))
            assert oracle.completed(start, info) == set()


def test_reset_is_seeded():
    with PlayTableEnv("C", seed=7, render=False) as a, PlayTableEnv("C", seed=7, render=False) as b:
        np.testing.assert_allclose(a.reset()["scene_obs"], b.reset()["scene_obs"], atol=1e-6)
    with pytest.raises(ValueError, match="unknown scene"):
        PlayTableEnv("E")


def test_a_block_off_the_table_lands_on_the_floor_and_is_no_push(env):
    env.reset()
    start = env.get_info()
    uid = env.handles.blocks["red_block"]
    env.p.resetBasePositionAndOrientation(uid, [0.9, 0.3, 0.1], [0, 0, 0, 1], physicsClientId=env.client)
    for _ in range(40):
        _, _, _, info = env.step(np.array([0, 0, 0, 0, 0, 0, 1.0]))
    assert info["blocks"]["red_block"]["support"] == "floor"
    assert -0.8 < info["blocks"]["red_block"]["pos"][2] < -0.7
    assert "push_red_block_right" not in TaskOracle().completed(start, info)
