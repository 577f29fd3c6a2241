"""Symbolic state: imposing a state and reading it back from the physics."""

import numpy as np
import pytest

from robobert.sim import PlayTableEnv
from robobert.sim.symbolic import SymbolicStateError, block_poses, random_state


@pytest.mark.parametrize("scene", ["A", "B", "C", "D"])
def test_imposed_state_round_trips(scene):
    rng = np.random.default_rng(ord(scene))
    with PlayTableEnv(scene, seed=0, render=False) as env:
        for i in range(6):
            state = random_state(rng)
            env.set_symbolic_state(state, seed=i)
            for _ in range(5):  # and it stays so while nothing moves
                env.step(np.array([0, 0, 0, 0, 0, 0, 1.0]))
            assert env.get_symbolic_state() == state


def test_every_place_and_fixture_value():
    with PlayTableEnv("A", seed=0, render=False) as env:
        for state in (
            {"led": 1, "lightbulb": 1, "slider": "left", "drawer": "open", "red_block": "drawer",
             "blue_block": "slider_right", "pink_block": "table"},
            {"led": 0, "lightbulb": 0, "slider": "right", "drawer": "closed", "red_block": "slider_left",
             "blue_block": "table", "pink_block": "drawer"},
        ):
            env.set_symbolic_state(state, seed=1)
            assert env.get_symbolic_state() == dict(state, grasped=0)
            obs = env.get_obs()
            assert obs["scene_obs"][5] == state["led"] and obs["scene_obs"][4] == state["lightbulb"]


def test_table_shuffle_is_seeded():
    state = {"led": 0, "lightbulb": 0, "slider": "right", "drawer": "closed", "red_block": "table",
             "blue_block": "table", "pink_block": "table"}
    with PlayTableEnv("A", seed=0, render=False) as env:
        a = env.set_symbolic_state(state, seed=5)["scene_obs"][6:]
        b = env.set_symbolic_state(state, seed=5)["scene_obs"][6:]
        c = env.set_symbolic_state(state, seed=6)["scene_obs"][6:]
    np.testing.assert_allclose(a, b, atol=1e-5)
    assert np.abs(a - c).max() > 0.01


@pytest.mark.parametrize("bad, words", [
    ({"led": 0}, "lacks"),
    ({"led": 2, "lightbulb": 0, "slider": "left", "drawer": "open", "red_block": "table",
      "blue_block": "table", "pink_block": "table"}, "led=2"),
    ({"led": 0, "lightbulb": 0, "slider": "up", "drawer": "open", "red_block": "table",
      "blue_block": "table", "pink_block": "table"}, "slider='up'"),
    ({"led": 0, "lightbulb": 0, "slider": "left", "drawer": "open", "red_block": "slider_left",
      "blue_block": "slider_left", "pink_block": "table"}, "at most 1"),
    ({"led": 0, "lightbulb": 0, "slider": "left", "drawer": "open", "red_block": "table",
      "blue_block": "table", "pink_block": "table", "grasped": 1}, "grasped"),
    ({"led": 0, "lightbulb": 0, "slider": "left", "drawer": "open", "red_block": "floor",
      "blue_block": "table", "pink_block": "table"}, "red_block='floor'"),
])
def test_bad_states_are_rejected(bad, words):
    with PlayTableEnv("A", seed=0, render=False) as env:
        with pytest.raises(SymbolicStateError, match=words):
            env.set_symbolic_state(bad, seed=0)


def test_lights_are_visible_in_the_static_camera():
    base = {"led": 0, "lightbulb": 0, "slider": "right", "drawer": "closed", "red_block": "table",
            "blue_block": "table", "pink_block": "table"}
    with PlayTableEnv("A", seed=0, static_size=(96, 96)) as env:
        dark = env.set_symbolic_state(base, seed=2)["rgb_obs"]["rgb_static"].astype(int)
        led = env.set_symbolic_state(dict(base, led=1), seed=2)["rgb_obs"]["rgb_static"].astype(int)
        bulb = env.set_symbolic_state(dict(base, lightbulb=1), seed=2)["rgb_obs"]["rgb_static"].astype(int)
    # a lit LED adds green, a lit bulb yellow (red + green), somewhere in the image
    assert (led[..., 1] - dark[..., 1]).max() > 60
    assert ((bulb[..., 0] - dark[..., 0]).max() > 40) and ((bulb[..., 1] - dark[..., 1]).max() > 40)
    env.close()
    with pytest.raises(RuntimeError, match="closed"):
        env.step(np.zeros(7))


def test_block_poses_read_the_blocks_out_of_scene_obs():
    with PlayTableEnv("B", seed=0, render=False) as env:
        env.set_symbolic_state(random_state(np.random.default_rng(3)), seed=2)
        poses, info = block_poses(env.get_obs()["scene_obs"]), env.get_info()
        for name, block in info["blocks"].items():
            np.testing.assert_allclose(poses[name][:3], block["pos"], atol=1e-5)
            np.testing.assert_allclose(poses[name][3:], block["euler"], atol=1e-5)
    stacked = block_poses(np.zeros((5, 24)))
    assert stacked["pink_block"].shape == (5, 6)
    with pytest.raises(ValueError, match="24 values"):
        block_poses(np.zeros(23))
