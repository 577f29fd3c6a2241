"""Random fixture layouts: ``scenes.random_layout``, ``PlayTableEnv.set_layout`` and ``robobert collect
--fixture-jitter / --fixture-swap``."""

import dataclasses
import math

import numpy as np
import pytest

from robobert.sim.env import PlayTableEnv
from robobert.sim.experts import ScriptedExpert, run_expert
from robobert.sim.recorder import CollectConfig, collect, run_demo
from robobert.sim.scenes import (DRAWER_NEAREST_Y, FIXTURE_FARTHEST_Y, JITTER_CLEARANCE, MAX_JITTER, SWITCH_FARTHEST_X,
                                  get_scene, random_layout, same_look, within_reach)


def _offset(a, b):
    return (a[0] - b[0], a[1] - b[1])


@pytest.mark.parametrize("scene", ["A", "B", "C", "D"])
def test_jitter_moves_each_fixture_group_within_the_radius(scene):
    base = get_scene(scene)
    radius = 0.08
    offsets = []
    for seed in range(40):
        moved = random_layout(base, np.random.default_rng(seed), radius)
        assert moved.name == base.name and same_look(moved, base)
        button = _offset(moved.button_xy, base.button_xy)
        switch = _offset(moved.switch_xy, base.switch_xy)
        drawer = _offset(moved.drawer_xy, base.drawer_xy)
        assert np.allclose(_offset(moved.led_xy, base.led_xy), button)  # the LED goes with its button
        assert np.allclose(_offset(moved.lightbulb_xy, base.lightbulb_xy), switch)
        for d in (button, switch, drawer):
            assert max(abs(d[0]), abs(d[1])) <= radius
        apart = min(JITTER_CLEARANCE, math.dist(base.button_xy, base.switch_xy))
        assert math.dist(moved.button_xy, moved.switch_xy) >= apart
        kept = ("slider_x", "table_slots", "table_texture", "table_rgb", "block_size")
        assert [getattr(moved, f) for f in kept] == [getattr(base, f) for f in kept]
        offsets.append(button + switch + drawer)
    offsets = np.array(offsets)
    assert np.all(offsets.std(axis=0) > radius / 4)  # every group really moves, independently of the others
    assert abs(np.corrcoef(offsets[:, 0], offsets[:, 2])[0, 1]) < 0.5
    again = random_layout(base, np.random.default_rng(7), radius)
    assert again == random_layout(base, np.random.default_rng(7), radius)
    assert random_layout(base, np.random.default_rng(0), 0.0) == base


@pytest.mark.parametrize("scene", ["A", "B", "C", "D"])
def test_swap_trades_the_button_and_the_switch_and_leaves_the_lights(scene):
    base = get_scene(scene)
    swapped = random_layout(base, np.random.default_rng(0), swap=1.0)
    assert (swapped.button_xy, swapped.switch_xy) == (base.switch_xy, base.button_xy)
    assert (swapped.led_xy, swapped.lightbulb_xy, swapped.drawer_xy) == (base.led_xy, base.lightbulb_xy, base.drawer_xy)
    outcomes = {random_layout(base, np.random.default_rng(seed), swap=0.5).button_xy for seed in range(40)}
    assert outcomes == {base.button_xy, base.switch_xy}
    both = random_layout(base, np.random.default_rng(1), jitter=0.05, swap=1.0)
    assert math.dist(both.button_xy, base.switch_xy) <= 0.05 * math.sqrt(2)


@pytest.mark.parametrize("scene", ["A", "D"])
def test_lights_apart_moves_each_light_on_its_own(scene):
    base = get_scene(scene)
    radius = 0.12
    rel_led, rel_bulb = [], []
    for seed in range(40):
        moved = random_layout(base, np.random.default_rng(seed), radius, lights_apart=True)
        assert same_look(moved, base)
        for light in ("led_xy", "lightbulb_xy"):
            d = _offset(getattr(moved, light), getattr(base, light))
            assert max(abs(d[0]), abs(d[1])) <= radius  # each light within the radius of its own place
            for fixture in ("button_xy", "switch_xy", "drawer_xy"):  # and as clear of the fixtures as before
                need = min(JITTER_CLEARANCE, math.dist(getattr(base, light), getattr(base, fixture))) - 1e-9
                assert math.dist(getattr(moved, light), getattr(moved, fixture)) >= need
        rel_led.append(_offset(moved.led_xy, moved.button_xy))
        rel_bulb.append(_offset(moved.lightbulb_xy, moved.switch_xy))
    # where a light stands relative to its fixture now varies (without the option it is fixed)
    assert np.std(np.array(rel_led), axis=0).min() > radius / 4
    assert np.std(np.array(rel_bulb), axis=0).min() > radius / 4
    grouped = random_layout(base, np.random.default_rng(3), radius)
    assert np.allclose(_offset(grouped.led_xy, base.led_xy), _offset(grouped.button_xy, base.button_xy))
    swapped = random_layout(base, np.random.default_rng(3), radius, swap=1.0, lights_apart=True)
    assert math.dist(swapped.button_xy, base.switch_xy) <= radius * math.sqrt(2)


@pytest.mark.parametrize("scene", ["A", "B", "C", "D"])
def test_layouts_keep_the_fixtures_within_the_experts_reach(scene):
    base = get_scene(scene)
    assert within_reach(vars(base))  # every scene's own layout is
    layouts = [random_layout(base, np.random.default_rng(seed), MAX_JITTER, 0.5, lights_apart=True)
               for seed in range(200)]
    for moved in layouts:
        assert within_reach(vars(moved))
        assert moved.drawer_xy[1] >= DRAWER_NEAREST_Y and abs(moved.switch_xy[0]) <= SWITCH_FARTHEST_X
        assert max(moved.button_xy[1], moved.switch_xy[1]) <= FIXTURE_FARTHEST_Y
    # the limits cut into the draws (without them, a third of the drawers would stand nearer the robot)
    drawer_y = [m.drawer_xy[1] for m in layouts]
    assert min(drawer_y) < DRAWER_NEAREST_Y + 0.02 and max(drawer_y) > base.drawer_xy[1] + 0.1
    assert not within_reach({**vars(base), "drawer_xy": (base.drawer_xy[0], DRAWER_NEAREST_Y - 0.01)})
    assert not within_reach({**vars(base), "button_xy": (base.button_xy[0], FIXTURE_FARTHEST_Y + 0.01)})


@pytest.mark.parametrize("task,field,xy", [
    ("close_drawer", "drawer_xy", (-0.43, DRAWER_NEAREST_Y)),  # the open handle at the workspace's near edge
    ("turn_on_led", "button_xy", (0.23, FIXTURE_FARTHEST_Y)),  # pressed beside the shelf
    ("turn_off_lightbulb", "switch_xy", (SWITCH_FARTHEST_X, 0.39)),  # pushed back from the workspace's side
])
def test_the_expert_works_the_fixtures_at_the_reach_limits(task, field, xy):
    with PlayTableEnv("B", seed=0, static_size=(32, 32), gripper_size=(32, 32)) as env:
        env.set_layout(dataclasses.replace(get_scene("B"), **{field: xy}))
        ok, _ = run_demo(env, ScriptedExpert(env, noise=0.0, seed=0), task, np.random.default_rng(0), 360)
        assert ok, (task, xy)


def test_bad_layout_options_are_refused():
    for bad in (-0.01, 0.5, float("nan")):
        with pytest.raises(ValueError, match="fixture jitter"):
            random_layout(get_scene("A"), np.random.default_rng(0), bad)
    for bad in (-0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="fixture swap"):
            random_layout(get_scene("A"), np.random.default_rng(0), swap=bad)
    with pytest.raises(ValueError, match="fixture_jitter"):
        CollectConfig(fixture_jitter=0.3)
    with pytest.raises(ValueError, match="fixture_swap"):
        CollectConfig(fixture_swap=2.0)
    with pytest.raises(ValueError, match="fixture_lights_apart"):
        CollectConfig(fixture_lights_apart=True)  # without a jitter it would move nothing


def test_set_layout_moves_the_bodies_and_the_expert_follows():
    base = get_scene("C")
    moved = random_layout(base, np.random.default_rng(3), 0.08, swap=1.0)
    with PlayTableEnv("C", seed=0, static_size=(64, 64), gripper_size=(32, 32)) as env:
        before = env.render()["rgb_static"]
        env.set_layout(moved)
        env.reset()
        p, c, h = env.p, env.client, env.handles
        for uid, xy in ((h.button, moved.button_xy), (h.led, moved.led_xy), (h.switch, moved.switch_xy),
                        (h.lightbulb, moved.lightbulb_xy), (h.drawer, moved.drawer_xy)):
            assert np.allclose(p.getBasePositionAndOrientation(uid, physicsClientId=c)[0][:2], xy, atol=1e-6)
        assert np.abs(env.render()["rgb_static"].astype(int) - before).sum() > 0
        drawer_open = env.get_info()["scene"]["drawer"] >= 0.1
        for task in ("turn_off_led" if env.led else "turn_on_led", "close_drawer" if drawer_open else "open_drawer"):
            ok, _ = run_expert(env, ScriptedExpert(env, noise=0.0, seed=0), task, 360)
            assert ok, task
        with pytest.raises(ValueError, match="not scene C"):
            env.set_layout(get_scene("D"))


def test_collect_with_fixture_jitter_keeps_the_states_and_moves_the_fixtures(tmp_path):
    common = dict(scenes=["A"], tasks=["turn_on_lightbulb"], episodes_per_task=2, static_size=(48, 48),
                  gripper_size=(16, 16), max_steps=200)
    plain = collect(CollectConfig(out=str(tmp_path / "plain"), **common), progress=False)
    moved = collect(CollectConfig(out=str(tmp_path / "moved"), fixture_jitter=0.08, **common), progress=False)
    swapped = collect(CollectConfig(out=str(tmp_path / "swapped"), fixture_swap=1.0, **common), progress=False)
    starts = [np.load(d / "ep_start_end_ids.npy")[:, 0] for d in (plain, moved, swapped)]
    for i in range(2):
        with np.load(plain / f"episode_{starts[0][i]:07d}.npz") as a:
            for other, start in ((moved, starts[1]), (swapped, starts[2])):
                with np.load(other / f"episode_{start[i]:07d}.npz") as b:
                    # the same drawn state (the layout has its own random stream) in another fixture layout: same
                    # fixture joints and robot (a block in the drawer would move with it)
                    assert np.array_equal(a["scene_obs"][:6], b["scene_obs"][:6])
                    assert np.array_equal(a["robot_obs"], b["robot_obs"])
                    assert not np.array_equal(a["rgb_static"], b["rgb_static"])
    ann = np.load(swapped / "lang_annotations" / "auto_lang_ann.npy", allow_pickle=True).item()
    assert ann["language"]["task"][-1] == "turn_on_lightbulb"  # the expert found the switch at the button's place
    with pytest.raises(ValueError, match="fixture_jitter"):
        collect(CollectConfig(out=str(tmp_path / "moved"), fixture_jitter=0.05, **common), progress=False)


def test_quickstart_and_collect_options_reach_the_recording(tmp_path):
    import argparse
    import json

    from robobert.quickstart import config_from_args, register
    from robobert.quickstart.phases import _collect

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    args = parser.parse_args(["quickstart", "--out", str(tmp_path / "qs"), "--fixture-jitter", "0.05",
                              "--fixture-swap", "0.25", "--random-looks", "0.3", "--tasks",
                              "turn_on_led", "--episodes-per-task", "1", "--follow-up-tasks", "0", "--static-size", "32",
                              "--gripper-size", "16", "--workers", "1", "--speed", "1", "--grounding-frames", "0"])
    cfg = config_from_args(args)
    assert (cfg.fixture_jitter, cfg.fixture_swap, cfg.random_looks) == (0.05, 0.25, 0.3)
    default = config_from_args(parser.parse_args(["quickstart", "--speed", "1"]))
    assert (default.fixture_jitter, default.fixture_swap) == (0.15, 0.5)  # the quickstart moves them by default
    _collect(cfg, tmp_path / "qs" / "data", progress=False)
    saved = json.loads((tmp_path / "qs" / "data" / "collect_config_training.json").read_text())
    assert (saved["fixture_jitter"], saved["fixture_swap"], saved["random_looks"]) == (0.05, 0.25, 0.3)


def test_collect_cli_refuses_a_jitter_too_large(tmp_path):
    import subprocess
    import sys

    cmd = [sys.executable, "-m", "robobert.cli", "collect", str(tmp_path / "d"), "--fixture-jitter", "0.4"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "fixture_jitter must be between 0 and 0.15 m" in proc.stderr
    assert not (tmp_path / "d" / "training").exists()


def test_collect_cli_refuses_lights_apart_without_a_jitter(tmp_path):
    import subprocess
    import sys

    cmd = [sys.executable, "-m", "robobert.cli", "collect", str(tmp_path / "d"), "--lights-apart"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "needs fixture_jitter > 0" in proc.stderr
    assert not (tmp_path / "d" / "training").exists()
