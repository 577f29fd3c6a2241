"""Scripted experts solve every supported task in every scene, and the oracle sees it.

One seed per task and scene here (a few hundred physics episodes, no rendering); the benchmark
``benchmarks/sim_speed.py`` measures the success rate over 20 seeds.
"""

import numpy as np
import pytest

from robobert.sim import PlayTableEnv
from robobert.sim.experts import ScriptedExpert, TaskNotFeasible, grasp_yaw
from robobert.sim.oracle import TaskOracle
from robobert.sim.recorder import run_demo
from robobert.sim.tasks import TASKS


@pytest.mark.parametrize("scene", ["A", "B", "C", "D"])
def test_every_expert_succeeds(scene):
    failures = []
    with PlayTableEnv(scene, seed=0, render=False) as env:
        for i, task in enumerate(TASKS):
            rng = np.random.default_rng(1000 * ord(scene) + i)
            expert = ScriptedExpert(env, noise=0.05, seed=i)
            ok, anns = run_demo(env, expert, task, rng)
            if not ok:
                failures.append(task)
            else:
                assert anns[-1][2] == task
    assert failures == []


def test_demo_is_physical_and_seen_by_the_oracle():
    """The expert only acts through env.step; the oracle, reading the physics, reports the lift."""
    with PlayTableEnv("A", seed=0, render=False) as env:
        state = {"led": 0, "lightbulb": 0, "slider": "right", "drawer": "closed", "red_block": "table",
                 "blue_block": "slider_left", "pink_block": "slider_right"}
        env.set_symbolic_state(state, seed=0)
        start = env.get_info()
        expert = ScriptedExpert(env, "lift_red_block_table")
        actions, done_at = [], None
        oracle = TaskOracle()
        for step in range(300):
            action = expert.act()
            assert action.shape == (7,) and action.dtype == np.float32
            assert np.all(np.abs(action[:6]) <= 1) and action[6] in (-1.0, 1.0)
            actions.append(action)
            _, _, _, info = env.step(action)
            if "lift_red_block_table" in oracle.completed(start, info):
                done_at = step
                break
        assert done_at is not None
        # the block is held by the two fingers (contact + friction), nothing else touches it
        assert info["blocks"]["red_block"]["contacts"] == ["robot"]
        assert info["robot"]["holding"] == ["red_block"]
        # opening the gripper drops it: no attachment holds the block
        for _ in range(30):
            _, _, _, info = env.step(np.array([0, 0, 0, 0, 0, 0, 1.0]))
        assert info["blocks"]["red_block"]["support"] == "table"
        assert info["robot"]["holding"] == []


def test_infeasible_tasks_are_refused():
    with PlayTableEnv("B", seed=0, render=False) as env:
        env.set_symbolic_state({"led": 1, "lightbulb": 0, "slider": "left", "drawer": "open", "red_block": "table",
                                "blue_block": "table", "pink_block": "table"}, seed=0)
        expert = ScriptedExpert(env)
        for task in ("turn_on_led", "open_drawer", "move_slider_left", "place_in_slider", "unstack_block",
                     "lift_red_block_drawer"):
            assert not expert.feasible(task)
            with pytest.raises(TaskNotFeasible):
                expert.start(task)
        assert expert.feasible("turn_off_led") and expert.feasible("close_drawer")


def test_grasp_yaw_keeps_the_wrist_in_range():
    for block_yaw in np.linspace(-np.pi, np.pi, 37):
        for turn in (0.0, 1.36, -1.36):
            yaw = grasp_yaw(block_yaw, turn)
            offset = yaw - np.pi / 2
            assert max(abs(offset), abs(offset + turn)) <= np.pi / 2 + 1e-9
            # the fingers meet two faces of the cube: offset = block yaw modulo 90 deg
            assert abs(np.sin(2 * (yaw - np.pi / 2 - block_yaw))) < 1e-9
