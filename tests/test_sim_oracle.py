"""The task oracle's thresholds on hand-made info dicts (CALVIN's semantics)."""

import copy

import numpy as np
import pytest

from robobert.sim.oracle import TaskOracle, relative_euler_deg


def _quat_z(deg):
    a = np.radians(deg) / 2
    return [0.0, 0.0, float(np.sin(a)), float(np.cos(a))]


def _block(x, y, z=0.025, yaw=0.0, contacts=("table",), support="table"):
    return {"pos": [x, y, z], "orn": _quat_z(yaw), "euler": [0, 0, np.radians(yaw)], "size": 0.05,
            "contacts": sorted(contacts), "support": support, "held": False, "location": "table"}


def _info(**blocks):
    base = {"red_block": _block(0.0, 0.4), "blue_block": _block(0.2, 0.4), "pink_block": _block(-0.2, 0.4)}
    base.update(blocks)
    return {"scene_name": "A", "robot": {"contacts": [], "holding": []},
            "scene": {"slider": 0.0, "drawer": 0.0, "button": 0.0, "switch": 0.0, "led": 0, "lightbulb": 0},
            "blocks": base}


oracle = TaskOracle()


def test_nothing_changed_nothing_done():
    assert oracle.completed(_info(), _info()) == set()


@pytest.mark.parametrize("yaw, expect", [(70, "rotate_red_block_left"), (-70, "rotate_red_block_right"),
                                         (50, None), (-55, None)])
def test_rotation_threshold(yaw, expect):
    end = _info(red_block=_block(0.0, 0.4, yaw=yaw))
    assert oracle.completed(_info(), end) == ({expect} if expect else set())


def test_rotation_needs_small_travel_and_a_resting_block():
    assert oracle.completed(_info(), _info(red_block=_block(0.12, 0.4, yaw=80))) == {"push_red_block_right"}
    held = _block(0.0, 0.4, z=0.03, yaw=80, contacts=("robot",), support=None)
    assert "rotate_red_block_left" not in oracle.completed(_info(), _info(red_block=held))
    assert relative_euler_deg(_quat_z(10), _quat_z(100))[2] == pytest.approx(90)


@pytest.mark.parametrize("dx, expect", [(0.12, "push_blue_block_right"), (-0.12, "push_blue_block_left"),
                                        (0.08, None), (-0.09, None)])
def test_push_threshold(dx, expect):
    end = _info(blue_block=_block(0.2 + dx, 0.4))
    assert oracle.completed(_info(), end) == ({expect} if expect else set())


def test_push_must_stay_on_the_same_surface():
    end = _info(blue_block=_block(0.35, 0.4, contacts=("drawer",), support="drawer"))
    assert "push_blue_block_right" not in oracle.completed(_info(), end)


def test_lift_needs_the_start_surface_and_only_the_robot():
    lifted = _block(0.0, 0.4, z=0.09, contacts=("robot",), support=None)
    assert oracle.completed(_info(), _info(red_block=lifted)) == {"lift_red_block_table"}
    low = _block(0.0, 0.4, z=0.06, contacts=("robot",), support=None)
    assert oracle.completed(_info(), _info(red_block=low)) == set()
    touching = _block(0.0, 0.4, z=0.09, contacts=("robot", "blue_block"), support=None)
    assert oracle.completed(_info(), _info(red_block=touching)) == set()
    on_shelf = _info(red_block=_block(0.1, 0.7, z=0.105, contacts=("slider",), support="slider"))
    lifted_shelf = _info(red_block=_block(0.1, 0.7, z=0.17, contacts=("robot",), support=None))
    assert oracle.completed(on_shelf, lifted_shelf) == {"lift_red_block_slider"}


def test_fixtures_thresholds():
    start = _info()
    for key, value, expect in (("slider", 0.16, "move_slider_left"), ("drawer", 0.13, "open_drawer"),
                               ("slider", 0.14, None), ("drawer", 0.11, None), ("led", 1, "turn_on_led"),
                               ("lightbulb", 1, "turn_on_lightbulb")):
        end = copy.deepcopy(start)
        end["scene"][key] = value
        assert oracle.completed(start, end) == ({expect} if expect else set())
        if expect:  # and back
            assert oracle.completed(end, start) == {expect.replace("left", "right").replace("open", "close")
                                                    .replace("_on_", "_off_")}


def test_place_stack_unstack():
    held = _block(0.1, 0.6, z=0.2, contacts=("robot",), support=None)
    start = _info(red_block=held)
    start["robot"]["contacts"] = ["red_block"]
    on_shelf = _info(red_block=_block(0.1, 0.7, z=0.105, contacts=("slider",), support="slider"))
    assert oracle.completed(start, on_shelf) == {"place_in_slider"}
    in_drawer = _info(red_block=_block(0.4, 0.2, z=0.04, contacts=("drawer",), support="drawer"))
    assert oracle.completed(start, in_drawer) == {"place_in_drawer"}
    still_held = _info(red_block=_block(0.1, 0.7, z=0.105, contacts=("robot", "slider"), support="slider"))
    assert oracle.completed(start, still_held) == set()
    stacked = _info(red_block=_block(0.2, 0.4, z=0.075, contacts=("blue_block",), support="blue_block"))
    assert oracle.completed(start, stacked) == {"stack_block"}
    back = _info(red_block=_block(0.0, 0.3, contacts=("table",), support="table"))
    assert "unstack_block" in oracle.completed(stacked, back)
    assert "unstack_block" not in oracle.completed(stacked, stacked)
