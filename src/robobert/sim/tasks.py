"""The play table's task vocabulary: which of CALVIN's tasks it supports and the project's own sentences.

- ``TASKS``: the 33 of CALVIN's 34 tasks the play table supports (all but ``push_into_drawer``: our
  drawer stands on the table, so no block can be pushed into it), in CALVIN's order. What a task is
  (category, precondition, effect) lives in :mod:`robobert.task_model`.
- ``train_sentences(name)``: at least 8 training instructions; ``eval_sentence(name)``: one evaluation
  instruction, never among the training ones; ``standard_sentence(name)``: the name with spaces.
"""

from __future__ import annotations

from robobert.data import language
from robobert.task_model import CALVIN_TASK_ORDER, PLAYTABLE

COLOURS = ("red", "blue", "pink")
TASKS: tuple[str, ...] = PLAYTABLE.task_order


class UnknownTaskError(ValueError):
    """A task name that is not one of CALVIN's (or not supported by the play table)."""


def check_task(name: str, supported_only: bool = True) -> str:
    pool = TASKS if supported_only else CALVIN_TASK_ORDER
    if name not in pool:
        hint = " (CALVIN's, but not supported by the play table)" if name in CALVIN_TASK_ORDER else ""
        raise UnknownTaskError(f"unknown task {name!r}{hint}; known tasks: {', '.join(pool)}")
    return name


def parse_tasks(text: str) -> list[str]:
    """``"all"`` or a comma-separated list of task names -> validated list."""
    if text.strip() == "all":
        return list(TASKS)
    names = [t.strip() for t in text.split(",") if t.strip()]
    if not names:
        raise UnknownTaskError("no task given")
    return [check_task(n) for n in names]


def named_block(task: str) -> str | None:
    """The block a task names (``"lift_red_block_table"`` -> ``"red_block"``), None for a task that
    names none (fixtures, ``stack_block``, ``unstack_block``)."""
    return next((f"{c}_block" for c in COLOURS if f"{c}_block" in task), None)


def standard_sentence(name: str) -> str:
    """RoboBERT's stage-1 "standard language" of a CALVIN task (checked): the training data's rule,
    :func:`robobert.data.language.standard_sentence`, so that evaluation and stage 1 use one sentence."""
    return language.standard_sentence(check_task(name, supported_only=False))


# Family templates: ({c} = colour). The last entry of each list is the evaluation sentence.
_ROTATE = {
    "right": ["rotate the {c} block to the right", "turn the {c} block clockwise", "twist the {c} block rightwards",
              "spin the {c} block a quarter turn clockwise", "grasp the {c} block and rotate it right",
              "give the {c} block a clockwise turn", "rotate the {c} cube to the right", "turn the {c} cube right",
              "take the {c} block and turn it to the right"],
    "left": ["rotate the {c} block to the left", "turn the {c} block counterclockwise", "twist the {c} block leftwards",
             "spin the {c} block a quarter turn counterclockwise", "grasp the {c} block and rotate it left",
             "give the {c} block an anticlockwise turn", "rotate the {c} cube to the left", "turn the {c} cube left",
             "take the {c} block and turn it to the left"],
}
_PUSH = {
    d: [f"push the {{c}} block to the {d}", f"slide the {{c}} block {d}wards", f"nudge the {{c}} block to the {d} side",
        f"shove the {{c}} cube {d}", f"move the {{c}} block to the {d} by pushing it", f"push the {{c}} cube towards the {d}",
        f"slide the {{c}} cube to the {d}", f"give the {{c}} block a push to the {d}", f"go push the {{c}} block {d}"]
    for d in ("right", "left")
}
_LIFT = {
    "table": ["lift the {c} block from the table", "pick up the {c} block on the table",
              "grasp the {c} block lying on the table and lift it", "raise the {c} cube off the table",
              "take the {c} block from the table", "pick the {c} cube up from the table",
              "lift the {c} cube that is on the table", "grab the {c} block off the table",
              "lift up the {c} block from the table surface"],
    "slider": ["lift the {c} block from the shelf", "pick up the {c} block in the sliding cabinet",
               "take the {c} block off the shelf", "grasp the {c} cube on the shelf and lift it",
               "raise the {c} block from the slider", "pick the {c} cube out of the cabinet",
               "grab the {c} block from the shelf", "lift the {c} cube off the sliding cabinet",
               "lift the {c} block that sits on the shelf"],
    "drawer": ["lift the {c} block from the drawer", "pick up the {c} block in the drawer",
               "take the {c} block out of the drawer", "grasp the {c} cube inside the drawer and lift it",
               "raise the {c} block out of the drawer", "pick the {c} cube up from the drawer",
               "grab the {c} block lying in the drawer", "lift the {c} cube out of the drawer",
               "get the {c} block out of the drawer"],
}
_FIXED = {
    "move_slider_left": ["move the sliding door to the left", "push the slider to the left", "slide the door left",
                         "shift the sliding door to the left side", "move the slider left",
                         "push the sliding door leftwards", "slide the cabinet door to the left",
                         "uncover the right half of the shelf by moving the door left",
                         "move the door of the cabinet all the way left"],
    "move_slider_right": ["move the sliding door to the right", "push the slider to the right", "slide the door right",
                          "shift the sliding door to the right side", "move the slider right",
                          "push the sliding door rightwards", "slide the cabinet door to the right",
                          "uncover the left half of the shelf by moving the door right",
                          "move the door of the cabinet all the way right"],
    "open_drawer": ["open the drawer", "pull the drawer open", "pull out the drawer", "slide the drawer open",
                    "open the drawer towards you", "hook the drawer handle and pull", "pull the handle to open the drawer",
                    "make the drawer open", "go open the drawer"],
    "close_drawer": ["close the drawer", "push the drawer shut", "push the drawer in", "slide the drawer closed",
                     "shut the drawer", "push the handle to close the drawer", "close the drawer completely",
                     "push the drawer back in", "go close the drawer"],
    "place_in_slider": ["place the block on the shelf", "put the block in the sliding cabinet",
                        "set the block down in the cabinet", "drop the block on the shelf",
                        "store the block in the sliding cabinet", "put the grasped block on the shelf",
                        "place the object in the cabinet", "leave the block on the shelf",
                        "put the block you hold into the cabinet"],
    "place_in_drawer": ["place the block in the drawer", "put the block into the drawer", "drop the block in the drawer",
                        "store the block in the drawer", "set the block down inside the drawer",
                        "put the grasped block in the drawer", "place the object in the drawer",
                        "leave the block in the drawer", "put the block you hold into the drawer"],
    "stack_block": ["stack the block on top of another block", "put the block on another block",
                    "place the block on top of the other one", "build a tower of two blocks", "stack the blocks",
                    "set the block down on a block", "pile the block onto another block",
                    "put one block on top of another", "stack the grasped block on a different block"],
    "unstack_block": ["unstack the blocks", "take the top block off the other one",
                      "remove the block from the top of the stack", "take the stack apart",
                      "lift the upper block off the stack", "separate the stacked blocks",
                      "put the top block back on the table", "take down the stacked block",
                      "take off the block that is stacked"],
    "turn_on_led": ["turn on the led", "switch on the green light", "press the button to turn the led on",
                    "make the led light up", "push the button so the led turns on", "light up the green lamp",
                    "activate the led", "turn the led on", "toggle the button to switch the green light on"],
    "turn_off_led": ["turn off the led", "switch off the green light", "press the button to turn the led off",
                     "make the led go dark", "push the button so the led turns off", "put out the green lamp",
                     "deactivate the led", "turn the led off", "toggle the button to switch the green light off"],
    "turn_on_lightbulb": ["turn on the lightbulb", "switch the light bulb on", "move the switch to turn on the bulb",
                          "make the yellow lamp light up", "flip the switch to turn on the light",
                          "turn the lightbulb on", "activate the light bulb", "push the switch to light the bulb",
                          "slide the switch so that the bulb lights up"],
    "turn_off_lightbulb": ["turn off the lightbulb", "switch the light bulb off", "move the switch to turn off the bulb",
                           "make the yellow lamp go dark", "flip the switch to turn off the light",
                           "turn the lightbulb off", "deactivate the light bulb", "push the switch to put out the bulb",
                           "slide the switch so that the bulb goes dark"],
}


def _sentences(name: str) -> list[str]:
    check_task(name)
    parts = name.split("_")
    if name.startswith("rotate_"):
        return [s.format(c=parts[1]) for s in _ROTATE[parts[3]]]
    if name.startswith("push_"):
        return [s.format(c=parts[1]) for s in _PUSH[parts[3]]]
    if name.startswith("lift_"):
        return [s.format(c=parts[1]) for s in _LIFT[parts[3]]]
    return list(_FIXED[name])


def train_sentences(name: str) -> list[str]:
    """The training instructions of a task (at least 8)."""
    return _sentences(name)[:-1]


def eval_sentence(name: str) -> str:
    """The one evaluation instruction of a task (held out from training)."""
    return _sentences(name)[-1]
