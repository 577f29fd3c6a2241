"""Task names, categories and instruction sentences of the play table."""

import pytest

from robobert.sim.tasks import (CALVIN_TASKS, CATEGORIES, TASKS, UnknownTaskError, eval_sentence, parse_tasks,
                                standard_sentence, task_category, task_precondition, train_sentences)


def test_calvin_names():
    assert len(CALVIN_TASKS) == 34 and len(set(CALVIN_TASKS)) == 34
    assert set(CALVIN_TASKS) - set(TASKS) == {"push_into_drawer"}
    required = {"open_drawer", "close_drawer", "move_slider_left", "move_slider_right", "turn_on_led", "turn_off_led",
                "turn_on_lightbulb", "turn_off_lightbulb", "place_in_slider", "place_in_drawer", "stack_block",
                "unstack_block"}
    required |= {f"{v}_{c}_block_{d}" for v in ("push", "rotate") for c in ("red", "blue", "pink") for d in ("left", "right")}
    required |= {f"lift_{c}_block_table" for c in ("red", "blue", "pink")}
    assert required <= set(TASKS)


def test_categories():
    assert {task_category(t) for t in CALVIN_TASKS} == set(CATEGORIES)
    assert task_category("rotate_red_block_left") == task_category("rotate_pink_block_right") == "rotation"
    assert task_category("stack_block") == task_category("unstack_block") == "stack"
    assert task_category("open_drawer") == "drawer" and task_category("move_slider_left") == "slider"
    assert task_category("turn_on_led") == "led" != task_category("turn_on_lightbulb")
    with pytest.raises(UnknownTaskError, match="unknown task"):
        task_category("fly_away")


def test_sentences():
    all_train = set()
    evals = set()
    for t in TASKS:
        train = train_sentences(t)
        assert len(train) >= 8 and len(set(train)) == len(train)
        assert eval_sentence(t) not in train
        evals.add(eval_sentence(t))
        all_train |= set(train)
        colour = t.split("_")[1] if t.startswith(("push_", "rotate_", "lift_")) else None
        if colour:
            assert all(colour in s for s in train + [eval_sentence(t)])
    assert len(evals) == len(TASKS)  # one distinct evaluation sentence per task
    assert not evals & all_train  # never seen in training
    assert standard_sentence("rotate_red_block_left") == "rotate red block left"


def test_parse_and_preconditions():
    assert parse_tasks("all") == list(TASKS)
    assert parse_tasks("open_drawer, turn_on_led") == ["open_drawer", "turn_on_led"]
    with pytest.raises(UnknownTaskError, match="not supported"):
        parse_tasks("push_into_drawer")
    state = {"led": 0, "lightbulb": 1, "slider": "left", "drawer": "closed", "red_block": "table",
             "blue_block": "slider_right", "pink_block": "slider_left", "grasped": 0}
    assert task_precondition("open_drawer", state) and not task_precondition("close_drawer", state)
    assert task_precondition("turn_on_led", state) and not task_precondition("turn_on_lightbulb", state)
    assert task_precondition("lift_blue_block_slider", state)  # right half uncovered (door left)
    assert not task_precondition("lift_pink_block_slider", state)  # behind the door
    assert not task_precondition("place_in_slider", state)  # nothing held
    held = dict(state, red_block="grasped", grasped=1, blue_block="table")
    assert not task_precondition("place_in_slider", dict(held, blue_block="slider_right"))
    assert task_precondition("stack_block", held) and not task_precondition("open_drawer", held)


def test_named_block():
    from robobert.sim.tasks import named_block

    assert named_block("rotate_pink_block_left") == "pink_block" and named_block("open_drawer") is None
    assert named_block("lift_red_block_slider") == "red_block" and named_block("stack_block") is None
