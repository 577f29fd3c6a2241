"""CALVIN's task model, the one home of what a task is: names, order, categories, preconditions, effects.

The play table's experts and recorder and the long-horizon evaluation all query it. A scene is reasoned
about through a small symbolic state (CALVIN's):

    {"led": 0|1, "lightbulb": 0|1, "slider": "left"|"right", "drawer": "open"|"closed",
     "red_block": LOCATION, "blue_block": LOCATION, "pink_block": LOCATION, "grasped": 0|1}

where LOCATION is one of ``table``, ``slider_left``, ``slider_right`` or ``drawer`` (reachable in an
initial state: the first three), plus ``grasped``, ``stacked_top``, ``stacked_bottom`` in the states
that tasks produce (a block held in the fingers; the upper and the lower block of a stack). Each task
is a list of *alternatives* ``(condition, effect)``; a task can be attempted in a state when an
alternative's condition holds (a condition value may be a tuple of allowed values), it is applicable
in a chain when exactly one holds, and its effect overwrites the named keys. The 34 task names, their
order, their 11 categories, the alternatives and the 192 valid initial states follow CALVIN's
evaluation code, so the sequence generator built on top (``robobert.evaluate.sequences``) reproduces
CALVIN's chains. :func:`playtable_model` is the built-in table's variant (its physics differs in two
places).

A different benchmark plugs in by building its own :class:`SymbolicModel`.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from typing import Any, Mapping

State = dict[str, Any]
Condition = Mapping[str, Any]
Effect = Mapping[str, Any]

BLOCKS = ("red_block", "blue_block", "pink_block")
COLOURS = ("red", "blue", "pink")

# CALVIN's task order (it matters: the seeded sampler draws from this list).
CALVIN_TASK_ORDER: tuple[str, ...] = (
    *(f"rotate_{c}_block_{d}" for c in COLOURS for d in ("right", "left")),
    *(f"push_{c}_block_{d}" for c in COLOURS for d in ("right", "left")),
    "move_slider_left",
    "move_slider_right",
    "open_drawer",
    "close_drawer",
    *(f"lift_{c}_block_{where}" for c in COLOURS for where in ("table", "slider", "drawer")),
    "place_in_slider",
    "place_in_drawer",
    "stack_block",
    "unstack_block",
    "turn_on_lightbulb",
    "turn_off_lightbulb",
    "turn_on_led",
    "turn_off_led",
    "push_into_drawer",
)


def calvin_task_category(task: str) -> int:
    """CALVIN's category (1..11) of a task: a chain never holds two tasks of one category.

    rotate and push of any block: 1; slider: 2; drawer: 3; lift from the table: 4, from the slider: 5,
    from the drawer: 6; place in slider or drawer: 7; the four light switches: 8; push into drawer: 9;
    stack: 10; unstack: 11.
    """
    if task.startswith(("rotate_", "push_")) and task.endswith(("_left", "_right")) and "_block_" in task:
        return 1
    if task.startswith("move_slider_"):
        return 2
    if task in ("open_drawer", "close_drawer"):
        return 3
    if task.startswith("lift_"):
        return {"table": 4, "slider": 5, "drawer": 6}[task.rsplit("_", 1)[1]]
    if task.startswith("place_in_"):
        return 7
    if task.startswith(("turn_on_", "turn_off_")):
        return 8
    return {"push_into_drawer": 9, "stack_block": 10, "unstack_block": 11}[task]


def _calvin_alternatives() -> dict[str, list[tuple[Condition, Effect]]]:
    """CALVIN's preconditions and effects, one list of alternatives per task."""
    alts: dict[str, list[tuple[Condition, Effect]]] = {}
    for colour, block in zip(COLOURS, BLOCKS):
        for direction in ("right", "left"):
            for verb in ("rotate", "push"):
                alts[f"{verb}_{colour}_block_{direction}"] = [({block: "table", "grasped": 0}, {block: "table"})]
        lifted = {block: "grasped", "grasped": 1}
        alts[f"lift_{colour}_block_table"] = [({block: "table", "grasped": 0}, lifted)]
        # a block on a slider side is reachable when the sliding door is on the other side
        alts[f"lift_{colour}_block_slider"] = [
            ({block: "slider_left", "slider": "right", "grasped": 0}, lifted),
            ({block: "slider_right", "slider": "left", "grasped": 0}, lifted),
        ]
        alts[f"lift_{colour}_block_drawer"] = [({block: "drawer", "drawer": "open", "grasped": 0}, lifted)]
    alts["move_slider_left"] = [({"slider": "right", "grasped": 0}, {"slider": "left"})]
    alts["move_slider_right"] = [({"slider": "left", "grasped": 0}, {"slider": "right"})]
    alts["open_drawer"] = [({"drawer": "closed", "grasped": 0}, {"drawer": "open"})]
    alts["close_drawer"] = [({"drawer": "open", "grasped": 0}, {"drawer": "closed"})]
    # CALVIN's effect of place_in_slider names the side equal to the door's position
    alts["place_in_slider"] = [
        ({block: "grasped", "slider": side, "grasped": 1}, {block: f"slider_{side}", "grasped": 0})
        for block in BLOCKS
        for side in ("right", "left")
    ]
    alts["place_in_drawer"] = [
        ({block: "grasped", "drawer": "open", "grasped": 1}, {block: "drawer", "grasped": 0}) for block in BLOCKS
    ]
    pairs = [(top, bottom) for top in BLOCKS for bottom in BLOCKS if top != bottom]
    alts["stack_block"] = [
        ({top: "grasped", bottom: "table", "grasped": 1}, {top: "stacked_top", bottom: "stacked_bottom", "grasped": 0})
        for top, bottom in pairs
    ]
    alts["unstack_block"] = [
        ({top: "stacked_top", bottom: "stacked_bottom", "grasped": 0}, {top: "table", bottom: "table"})
        for top, bottom in pairs
    ]
    alts["turn_on_lightbulb"] = [({"lightbulb": 0, "grasped": 0}, {"lightbulb": 1})]
    alts["turn_off_lightbulb"] = [({"lightbulb": 1, "grasped": 0}, {"lightbulb": 0})]
    alts["turn_on_led"] = [({"led": 0, "grasped": 0}, {"led": 1})]
    alts["turn_off_led"] = [({"led": 1, "grasped": 0}, {"led": 0})]
    # pushing a block into the open drawer: the other two blocks must be away in the slider
    on_slider = ("slider_right", "slider_left")
    alts["push_into_drawer"] = [
        ({block: "table", **{o: on_slider for o in BLOCKS if o != block}, "drawer": "open", "grasped": 0},
         {block: "drawer", "grasped": 0})
        for block in BLOCKS
    ]
    return alts


def calvin_initial_states() -> list[State]:
    """CALVIN's 192 valid initial states, in CALVIN's enumeration order.

    led x lightbulb x slider x drawer (16 combinations) times the block placements with one or two
    blocks on the table and at most one block on each slider side (12 placements).
    """
    values = {
        "led": (0, 1),
        "lightbulb": (0, 1),
        "slider": ("right", "left"),
        "drawer": ("closed", "open"),
        "red_block": ("table", "slider_right", "slider_left"),
        "blue_block": ("table", "slider_right", "slider_left"),
        "pink_block": ("table", "slider_right", "slider_left"),
        "grasped": (0,),
    }
    states = []
    for combo in itertools.product(*values.values()):
        state = dict(zip(values, combo))
        where = [state[b] for b in BLOCKS]
        if where.count("table") in (1, 2) and where.count("slider_right") < 2 and where.count("slider_left") < 2:
            states.append(state)
    return states


def _holds(state: Mapping[str, Any], condition: Condition) -> bool:
    for key, wanted in condition.items():
        if key not in state:
            raise KeyError(f"symbolic state has no key {key!r} (keys: {sorted(state)})")
        if isinstance(wanted, tuple):
            if state[key] not in wanted:
                return False
        elif state[key] != wanted:
            return False
    return True


@dataclass(frozen=True, eq=False)
class SymbolicModel:
    """A benchmark's symbolic protocol: task order, categories, alternatives and initial states."""

    task_order: tuple[str, ...]
    categories: Mapping[str, int]
    alternatives: Mapping[str, list[tuple[Condition, Effect]]]
    initial_states: tuple[Mapping[str, Any], ...] = field(repr=False)

    def __post_init__(self) -> None:
        missing = [t for t in self.task_order if t not in self.alternatives or t not in self.categories]
        if missing:
            raise ValueError(f"tasks without preconditions/effects or category: {missing}")
        if len(set(self.task_order)) != len(self.task_order):
            raise ValueError("task_order lists a task twice")
        if not self.initial_states:
            raise ValueError("a symbolic model needs at least one initial state")

    def check_task(self, task: str) -> None:
        if task not in self.alternatives:
            raise KeyError(f"unknown task {task!r}; known tasks: {', '.join(self.task_order)}")

    def can_attempt(self, state: Mapping[str, Any], task: str) -> bool:
        """Whether some alternative of ``task`` holds in ``state`` (what a scripted expert or the recorder
        needs; a chain needs exactly one, see :meth:`apply`)."""
        self.check_task(task)
        return any(_holds(state, condition) for condition, _ in self.alternatives[task])

    def next_states(self, state: Mapping[str, Any], task: str) -> list[State]:
        """All states that ``task`` can produce from ``state`` (one per alternative whose condition holds)."""
        self.check_task(task)
        out = []
        for condition, effect in self.alternatives[task]:
            if _holds(state, condition):
                nxt = dict(state)
                nxt.update(effect)
                out.append(nxt)
        return out

    def apply(self, state: Mapping[str, Any], task: str) -> State:
        """The state after ``task``; raises ValueError unless exactly one alternative applies."""
        nxt = self.next_states(state, task)
        if len(nxt) != 1:
            raise ValueError(f"task {task!r} is {'not applicable' if not nxt else 'ambiguous'} in state {dict(state)}")
        return nxt[0]

    def is_valid_chain(self, state: Mapping[str, Any], tasks: list[str] | tuple[str, ...]) -> bool:
        """True when every task applies unambiguously after the previous ones and all categories differ."""
        current: Mapping[str, Any] = state
        for task in tasks:
            nxt = self.next_states(current, task)
            if len(nxt) != 1:
                return False
            current = nxt[0]
        cats = [self.categories[t] for t in tasks]
        return len(cats) == len(set(cats))


def calvin_model() -> SymbolicModel:
    """CALVIN's symbolic protocol (34 tasks, 11 categories, 192 initial states)."""
    return SymbolicModel(
        task_order=CALVIN_TASK_ORDER,
        categories={t: calvin_task_category(t) for t in CALVIN_TASK_ORDER},
        alternatives=_calvin_alternatives(),
        initial_states=tuple(calvin_initial_states()),
    )


CALVIN = calvin_model()

LOCATIONS = ("table", "slider_left", "slider_right", "drawer", "grasped", "stacked_top", "stacked_bottom")


def playtable_model(supported: tuple[str, ...] | list[str]) -> SymbolicModel:
    """CALVIN's protocol on the built-in play table: the same states, order, categories and sampling,
    restricted to the tasks the table supports, with the table's physics in two places.

    - ``place_in_slider``: CALVIN's tables say a block placed in the slider while the door is on the
      right ends on the *right* half, which the door covers; on the play table the block goes where it
      can go, on the uncovered half (door right -> ``slider_left``), and that half must be free.
    - ``place_in_drawer``: the table's drawer tray holds one block, so it must be empty. (From CALVIN's
      initial states a chain places at most one block, so this never changes which chains are valid.)
    """
    unknown = sorted(set(supported) - set(CALVIN_TASK_ORDER))
    if unknown:
        raise ValueError(f"not CALVIN tasks: {unknown}")
    order = tuple(t for t in CALVIN_TASK_ORDER if t in set(supported))
    alts = {t: a for t, a in _calvin_alternatives().items() if t in order}

    def elsewhere(block: str, place: str) -> dict[str, tuple[str, ...]]:
        return {o: tuple(v for v in LOCATIONS if v != place) for o in BLOCKS if o != block}

    if "place_in_slider" in alts:
        alts["place_in_slider"] = [
            ({block: "grasped", "slider": door, **elsewhere(block, free), "grasped": 1}, {block: free, "grasped": 0})
            for block in BLOCKS
            for door, free in (("right", "slider_left"), ("left", "slider_right"))
        ]
    if "place_in_drawer" in alts:
        alts["place_in_drawer"] = [
            ({block: "grasped", "drawer": "open", **elsewhere(block, "drawer"), "grasped": 1},
             {block: "drawer", "grasped": 0})
            for block in BLOCKS
        ]
    return SymbolicModel(
        task_order=order,
        categories={t: calvin_task_category(t) for t in order},
        alternatives=alts,
        initial_states=tuple(calvin_initial_states()),
    )


UNSUPPORTED_ON_PLAYTABLE = ("push_into_drawer",)
PLAYTABLE = playtable_model(tuple(t for t in CALVIN_TASK_ORDER if t not in UNSUPPORTED_ON_PLAYTABLE))


# -- the objects instructions name (object labels and the grounding readout, robobert.policy.grounding) -------
SCENE_OBJECTS = ("red_block", "blue_block", "pink_block", "button", "switch", "drawer_handle", "slider_handle",
                 "led", "lightbulb")
GRIPPER = "gripper"  # the hand itself: its TCP, between the fingertips (robot_obs[:3]); no instruction names it
OBJECTS = (*SCENE_OBJECTS, GRIPPER)
_FIXTURE_TASKS = {"move_slider_left": "slider_handle", "move_slider_right": "slider_handle",
                  "open_drawer": "drawer_handle", "close_drawer": "drawer_handle",
                  "turn_on_led": "button", "turn_off_led": "button",
                  "turn_on_lightbulb": "switch", "turn_off_lightbulb": "switch"}


def task_object(task: str) -> int:
    """Index into ``OBJECTS`` of the object a task's instruction names (what the hand must reach), or -1:
    a block task names its block, the LED tasks the button, the lightbulb tasks the switch, the drawer
    and slider tasks their handles; ``place_in_*``, ``stack_block`` and ``unstack_block`` name none."""
    blocks = [b for b in BLOCKS if f"_{b}_" in f"_{task}_"]
    name = blocks[0] if len(blocks) == 1 else _FIXTURE_TASKS.get(task)
    return -1 if name is None else OBJECTS.index(name)
