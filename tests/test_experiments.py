"""The research diagnostics of ``experiments/`` (single-subtask trials, the block probe, the steps curve):
their measuring functions on hand-made inputs. The end-to-end quickstart test runs each script on a
finished run."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"


def _load(name: str):
    """Import ``experiments/NAME.py`` as a module (the scripts are not part of the package)."""
    sys.path.insert(0, str(EXPERIMENTS))  # the scripts import their shared _run_folder helper
    try:
        spec = importlib.util.spec_from_file_location(name, EXPERIMENTS / f"{name}.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
    finally:
        sys.path.remove(str(EXPERIMENTS))
    return mod


def test_single_task_block_trace_measures_approach_grasp_and_other_blocks():
    mod = _load("single_task")
    blocks = np.array([[0.0, 0.0, 0.0], [0.3, 0.0, 0.0], [0.0, 0.3, 0.0]])
    # the gripper passes 2 cm from block 0 with the gripper open, then closes 1 cm from block 1
    trace = [(np.array([0.1, 0.0, 0.0]), 1.0, blocks), (np.array([0.02, 0.0, 0.0]), 1.0, blocks),
             (np.array([0.29, 0.0, 0.0]), -1.0, blocks)]
    near, closed, other = mod.block_approach(trace, 0)
    assert near == pytest.approx(0.02) and not closed and other
    near, closed, other = mod.block_approach(trace, 1)
    assert near == pytest.approx(0.01) and closed and not other  # block 0 was never nearer than 1 cm
    # where the gripper first goes down names the fixture or block it went for
    places = {"button": (0.4, 0.3), "switch": (0.4, 0.5)}
    high, low = mod.DESCENT_Z + 0.1, mod.DESCENT_Z - 0.01
    path = [(np.array([0.0, 0.0, high]), 1.0, blocks), (np.array([0.38, 0.48, low]), 1.0, blocks),
            (np.array([0.4, 0.3, low]), 1.0, blocks)]
    assert mod.first_descent(path, places, ("red", "blue", "pink")) == "switch"
    assert mod.descent_step(path) == 1 and mod.descent_step(path[:1]) is None
    # a trial that starts low (where another task ended) is traced from where it comes down after rising
    assert mod.descent_step([(np.array([0.1, 0.0, low]), 1.0, blocks)] + path) == 2
    assert mod.descent_step([(np.array([0.1, 0.0, low]), 1.0, blocks)] * 3) is None
    assert mod.end_pose({"tcp_pos": path[-1][0], "gripper_action": 1.0}) == (pytest.approx(low), False)
    assert mod.end_pose({"tcp_pos": [0.0, 0.0, 0.05], "gripper_action": -1.0}) == (pytest.approx(0.05), True)
    path[1] = (np.array([0.28, 0.02, low]), 1.0, blocks)
    assert mod.first_descent(path, places, ("red", "blue", "pink")) == "blue"
    assert mod.first_descent(path[:1], places, ("red", "blue", "pink")) == "none"
    path[1] = (np.array([0.2, 0.6, low]), 1.0, blocks)  # 20 cm from everything: an empty spot
    assert mod.first_descent(path, places, ("red", "blue", "pink")) == "nothing"
    from robobert.sim.env import PlayTableEnv
    from robobert.sim.experts import ScriptedExpert
    from robobert.sim.scenes import get_scene
    places = mod.scene_places(get_scene("D"))
    switch = np.array(places["switch"])  # D's switch: about B's button place
    assert np.allclose(switch.mean(0), get_scene("B").button_xy, atol=0.01) and switch[1, 0] - switch[0, 0] > 0.15
    assert mod.describe_place(places["button"]) == "(0.38, 0.50)" and mod.describe_place(places["switch"]) == \
        "(0.32..0.48, 0.29)"
    with PlayTableEnv("D", seed=0, render=False) as env:  # where the hand comes down to push the knob is the switch
        for task, bulb in (("turn_on_lightbulb", 0), ("turn_off_lightbulb", 1)):
            env.reset()
            env.set_symbolic_state({**env.get_symbolic_state(), "lightbulb": bulb})
            plan = ScriptedExpert(env, task)._plan
            down = next(w.pos for w in plan if w.pos[2] < mod.DESCENT_Z)
            assert mod.place_distance(places["switch"], down[:2]) < 0.02
            trail = [(np.array([0.0, 0.0, 0.2]), 1.0, blocks), (down, 1.0, blocks)]
            assert mod.first_descent(trail, places, ("red", "blue", "pink")) == "switch"
    with PlayTableEnv("B", seed=0, render=False) as env:  # the drawer is named by where the expert hooks it
        env.reset()
        expert = ScriptedExpert(env, "open_drawer")
        hook = next(w.pos for w in expert._plan if w.pos[2] < mod.DESCENT_Z)
    assert np.linalg.norm(np.array(mod.scene_places(get_scene("B"))["drawer"]) - hook[:2]) < 0.01


def test_block_probe_ridge_finds_a_linear_quantity_and_not_noise():
    mod = _load("block_probe")
    rng = np.random.default_rng(0)
    x = rng.standard_normal((600, 20))
    y = np.stack([x @ rng.standard_normal(20), rng.standard_normal(600)], axis=1)  # linear / pure noise
    r2, alpha = mod.ridge_r2(x[:400], y[:400], x[400:], y[400:])
    assert r2[0] > 0.99 and r2[1] < 0.05 and alpha > 0


def test_steps_curve_length_cap_and_rarely_solved_tasks():
    mod = _load("steps_curve")
    chains = [("a", "b", "c", "d", "e"), ("b", "a", "c", "d", "e"), ("c", "d", "e", "a", "b")]
    assert mod.length_cap(chains, set()) == 5.0
    assert mod.length_cap(chains, {"a"}) == pytest.approx((0 + 1 + 3) / 3)
    assert mod.length_cap(chains, {"a", "b"}) == pytest.approx(3 / 3)
    rows = [{"per_task": {"a": {"successes": 0, "attempts": 4}, "b": {"successes": 1, "attempts": 9},
                          "c": {"successes": 0, "attempts": 2}}},
            {"per_task": {"a": {"successes": 1, "attempts": 4}, "b": {"successes": 1, "attempts": 3}}}]
    # a: 1 of 8 (not rare), b: 2 of 12 (not rare at 10%), c: too few attempts to judge
    assert mod.rarely_solved(rows) == {}
    assert mod.rarely_solved(rows, rate=0.2) == {"a": (1, 8), "b": (2, 12)}


def test_single_task_draws_a_prior_task_after_which_the_trial_task_can_still_be_done():
    mod = _load("single_task")
    from robobert.task_model import PLAYTABLE
    state = {"red_block": "table", "blue_block": "table", "pink_block": "slider_right", "slider": "left",
             "drawer": "closed", "led": 0, "lightbulb": 0, "grasped": 0}
    rng = np.random.default_rng(0)
    drawn = {mod.draw_prior(state, "open_drawer", rng) for _ in range(200)}
    assert "open_drawer" not in drawn and None not in drawn and len(drawn) > 5
    for prior in drawn:  # each can be attempted now, and the drawer can still be opened after it
        assert PLAYTABLE.can_attempt(state, prior)
        assert all(PLAYTABLE.can_attempt(after, "open_drawer") for after in PLAYTABLE.next_states(state, prior))
    assert mod.draw_prior(state, "open_drawer", rng, exclude=tuple(drawn)) is None


def test_single_task_readout_trace_measures_the_readout_against_the_true_pixel(tmp_path):
    import torch

    from robobert.policy.configuration import GroundingConfig
    from robobert.policy.testing import micro_config
    from robobert.sim.env import PlayTableEnv
    from robobert.sim.objects import frame_labels
    from robobert.task_model import OBJECTS

    mod = _load("single_task")
    cfg = micro_config(grounding=GroundingConfig(objects=OBJECTS, condition="target"))
    sizes = {"rgb_static": (96, 96), "rgb_gripper": (84, 84)}

    class Fake:  # a policy whose condition ends with the readout's target (x, y) per camera, in [-1, 1]
        config = cfg
        where = np.zeros(4)

        def fuse(self, *a, **kw):
            row = np.concatenate([np.full(5, 7.0), self.where])
            return torch.tensor(np.tile(row, cfg.n_obs_steps)[None], dtype=torch.float32)

    policy = Fake()
    with PlayTableEnv("A", seed=0, render=False) as env:
        env.reset()
        trace = mod.ReadoutTrace(policy, env, sizes)
        lab = frame_labels(env.spec, env.scene_obs(), env.robot_obs(), sizes)
        switch, button = lab["rgb_static"][OBJECTS.index("switch")], lab["rgb_static"][OBJECTS.index("button")]
        assert switch[2] > 0 and button[2] > 0
        # first plan: the static readout 3, 4 px from the switch; then one on the button
        policy.where = np.array([*((switch[:2] + (3, 4)) / 48 - 1), 0.0, 0.0])
        trace.start("turn_on_lightbulb")
        policy.fuse()
        policy.where = np.array([*(button[:2] / 48 - 1), 0.0, 0.0])
        policy.fuse()
        trace.finish("turn_on_lightbulb", False)
    (first_static, _, median_static, _), = trace.rows["turn_on_lightbulb"][False]
    assert first_static == pytest.approx(5.0, abs=1e-3)
    assert median_static == pytest.approx((5.0 + np.hypot(*(button[:2] - switch[:2]))) / 2, rel=1e-4)
    assert trace.near["turn_on_lightbulb"][False] == {"switch": 1}
    table = trace.table()
    assert "| turn_on_lightbulb | - / 5.0 (1) |" in table and "turn_on_lightbulb: - / switch 1" in table
    with pytest.raises(SystemExit, match="names no object"):
        trace.start("stack_block")
    plain = Fake()
    plain.config = micro_config()
    with pytest.raises(SystemExit, match="grounding.condition"):
        mod.ReadoutTrace(plain, None, sizes)

    # "target+gripper": per camera the target's position, then the gripper's, whose error is reported too
    both = Fake()
    both.config = micro_config(grounding=GroundingConfig(objects=OBJECTS, condition="target+gripper"))
    with PlayTableEnv("A", seed=0, render=False) as env:
        env.reset()
        trace = mod.ReadoutTrace(both, env, sizes)
        hand = frame_labels(env.spec, env.scene_obs(), env.robot_obs(), sizes)["rgb_static"][OBJECTS.index("gripper")]
        both.where = np.array([*((switch[:2] + (3, 4)) / 48 - 1), *((hand[:2] + (6, 8)) / 48 - 1), 0, 0, 0, 0])
        trace.start("turn_on_lightbulb")
        both.fuse()
        trace.finish("turn_on_lightbulb", True)
    (first_static, _, median_static, _, hand_static, _), = trace.rows["turn_on_lightbulb"][True]
    assert first_static == pytest.approx(5.0, abs=1e-3) and hand_static == pytest.approx(10.0, abs=1e-3)
    assert "gripper rgb_static all plans" in trace.table() and trace.near["turn_on_lightbulb"][True] == {"switch": 1}


def test_fixture_reach_tells_a_reachable_drawer_from_one_too_near_the_robot():
    mod = _load("fixture_reach")
    rows = mod.reach_grid("B", "drawer", [(-0.43, 0.41), (-0.43, 0.30), (0.40, 0.29)])
    solved = {(x, y, task): ok for x, y, task, ok in rows}
    assert solved[(-0.43, 0.41, "open_drawer")] and solved[(-0.43, 0.41, "close_drawer")]  # B's own place
    assert solved[(-0.43, 0.30, "close_drawer")] is False  # the open handle lies outside the workspace
    assert solved[(0.40, 0.29, "open_drawer")] is None  # on the button: skipped
    with pytest.raises(ValueError, match="unknown fixture"):
        mod.reach_grid("B", "lamp", [(0.0, 0.4)])


def test_instruction_pairs_plan_gap_compares_the_instruction_with_the_noise():
    pairs = _load("instruction_pairs")
    base = np.zeros((4, 7))
    chunks = {("left", 0): base, ("right", 0): base + 0.1, ("left", 1): base + 0.4, ("right", 1): base}
    lang, noise = pairs.plan_gap(chunks)
    assert lang == pytest.approx(0.1) and noise == pytest.approx(0.4)
    import torch

    assert pairs.cosine(torch.tensor([1.0, 0.0]), torch.tensor([[2.0], [0.0]])) == pytest.approx(1.0)
    assert pairs.cosine(torch.tensor([1.0, 0.0]), torch.tensor([0.0, 3.0])) == pytest.approx(0.0)

