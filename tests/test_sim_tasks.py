"""Task names, categories and preconditions (the one task model) and the play table's sentences."""

import pytest

from robobert.sim.tasks import TASKS, UnknownTaskError, eval_sentence, parse_tasks, standard_sentence, train_sentences
from robobert.task_model import CALVIN, CALVIN_TASK_ORDER, PLAYTABLE


def test_calvin_names():
    assert len(CALVIN_TASK_ORDER) == 34 and len(set(CALVIN_TASK_ORDER)) == 34
    assert set(CALVIN_TASK_ORDER) - set(TASKS) == {"push_into_drawer"}
    required = {"open_drawer", "close_drawer", "move_slider_left", "move_slider_right", "turn_on_led", "turn_off_led",
                "turn_on_lightbulb", "turn_off_lightbulb", "place_in_slider", "place_in_drawer", "stack_block",
                "unstack_block"}
    required |= {f"{v}_{c}_block_{d}" for v in ("push", "rotate") for c in ("red", "blue", "pink") for d in ("left", "right")}
    required |= {f"lift_{c}_block_table" for c in ("red", "blue", "pink")}
    assert required <= set(TASKS)


def test_categories():
    cats = CALVIN.categories
    assert set(cats.values()) == set(range(1, 12))  # CALVIN's 11 categories
    assert cats["rotate_red_block_left"] == cats["push_pink_block_right"] == 1
    assert cats["open_drawer"] == cats["close_drawer"] == 3 != cats["move_slider_left"]
    assert cats["turn_on_led"] == cats["turn_off_lightbulb"] == 8
    assert cats["stack_block"] != cats["unstack_block"]
    assert PLAYTABLE.categories == {t: cats[t] for t in TASKS}  # the play table asks the same model
    with pytest.raises(KeyError, match="unknown task"):
        PLAYTABLE.can_attempt({}, "fly_away")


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
    can = PLAYTABLE.can_attempt
    assert can(state, "open_drawer") and not can(state, "close_drawer")
    assert can(state, "turn_on_led") and not can(state, "turn_on_lightbulb")
    assert can(state, "lift_blue_block_slider")  # right half uncovered (door left)
    assert not can(state, "lift_pink_block_slider")  # behind the door
    assert not can(state, "place_in_slider")  # nothing held
    held = dict(state, red_block="grasped", grasped=1, blue_block="table")
    assert not can(dict(held, blue_block="slider_right"), "place_in_slider")
    assert can(held, "stack_block") and not can(held, "open_drawer")
    # the play table's drawer tray holds one block (CALVIN's own model does not ask)
    full = dict(held, drawer="open", pink_block="drawer")
    assert not can(full, "place_in_drawer") and CALVIN.can_attempt(full, "place_in_drawer")
    assert can(dict(full, pink_block="table"), "place_in_drawer")
    # a stack: it can be taken apart; neither of its blocks can be rotated or pushed
    stacked = dict(state, red_block="stacked_top", blue_block="stacked_bottom")
    assert can(stacked, "unstack_block") and not can(state, "unstack_block")
    assert not can(stacked, "rotate_red_block_left") and not can(stacked, "push_blue_block_right")


def test_named_block():
    from robobert.sim.tasks import named_block

    assert named_block("rotate_pink_block_left") == "pink_block" and named_block("open_drawer") is None
    assert named_block("lift_red_block_slider") == "red_block" and named_block("stack_block") is None
