"""The four scene variants A-D of the play table.

All variants share the same kinds of fixture (a drawer, a sliding door on a shelf, a button with
an LED, a switch with a lightbulb, three blocks); they differ in table colour and texture, in
where the fixtures stand (B and D mirror the layout: the drawer moves to the robot's left and the
button/switch to its right) and in the block sizes, so that "train on A, B, C, test on D" asks a
policy to generalise to an unseen arrangement.

World frame: metres; the table top is the plane ``z = 0``; the robot base stands at the origin and
faces ``+y``; ``+x`` is the robot's right (CALVIN's "right"), ``-x`` its left.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

BLOCKS = ("red_block", "blue_block", "pink_block")
BLOCK_RGBA = {
    "red_block": (0.85, 0.12, 0.10, 1.0),
    "blue_block": (0.10, 0.25, 0.85, 1.0),
    "pink_block": (0.95, 0.45, 0.70, 1.0),
}


@dataclasses.dataclass(frozen=True)
class SceneSpec:
    """Geometry and appearance of one scene variant (positions are (x, y) on the table top, metres)."""

    name: str
    table_rgb: tuple[float, float, float]
    table_texture: str  # "wood" | "checker" | "stripes" | "speckle"
    fixture_rgb: tuple[float, float, float]
    slider_x: float  # x of the shelf centre; the shelf stands at the back (y = SLIDER_Y)
    drawer_xy: tuple[float, float]  # centre of the closed drawer tray
    button_xy: tuple[float, float]
    led_xy: tuple[float, float]
    switch_xy: tuple[float, float]
    lightbulb_xy: tuple[float, float]
    block_size: dict[str, float]  # edge length of each cube
    table_slots: tuple[tuple[float, float], ...]  # where blocks on the table may stand

    def __post_init__(self) -> None:
        if self.table_texture not in ("wood", "checker", "stripes", "speckle"):
            raise ValueError(f"scene {self.name}: unknown table texture {self.table_texture!r}")
        if set(self.block_size) != set(BLOCKS):
            raise ValueError(f"scene {self.name}: block sizes must be given for {BLOCKS}")
        if len(self.table_slots) < len(BLOCKS):
            raise ValueError(f"scene {self.name}: needs at least {len(BLOCKS)} table slots")


# Shared fixture geometry (metres).
SLIDER_Y = 0.68  # y of the shelf centre
SHELF_LENGTH = 0.50
SHELF_DEPTH = 0.16
SHELF_TOP = 0.08
DOOR_WIDTH = 0.25
SLIDER_RANGE = 0.25  # door travel; 0 = door covers the right half, SLIDER_RANGE = the left half
DRAWER_RANGE = 0.22  # tray travel towards the robot
DRAWER_OPEN = 0.20  # joint value of an open drawer in a symbolic state
SWITCH_RANGE = 0.08
BUTTON_TRAVEL = 0.012

# Rows 9 cm apart and, within a row, 26 cm between slots: a block pushed sideways (about 15 cm) never meets
# another one, and a turning hand at the back row stays clear of the shelf.
_SLOTS = ((-0.10, 0.29), (-0.16, 0.38), (0.10, 0.38), (0.0, 0.47))


def _mirror(xy: tuple[float, float]) -> tuple[float, float]:
    return (-xy[0], xy[1])


SCENES: dict[str, SceneSpec] = {
    "A": SceneSpec(
        name="A",
        table_rgb=(0.62, 0.45, 0.30),
        table_texture="wood",
        fixture_rgb=(0.85, 0.82, 0.75),
        slider_x=0.0,
        drawer_xy=(0.42, 0.40),
        button_xy=(-0.40, 0.28),
        led_xy=(-0.40, 0.37),
        switch_xy=(-0.38, 0.50),
        lightbulb_xy=(-0.46, 0.14),
        block_size={"red_block": 0.050, "blue_block": 0.050, "pink_block": 0.050},
        table_slots=_SLOTS,
    ),
    "B": SceneSpec(
        name="B",
        table_rgb=(0.55, 0.55, 0.58),
        table_texture="checker",
        fixture_rgb=(0.35, 0.40, 0.50),
        slider_x=0.03,
        drawer_xy=(-0.43, 0.41),
        button_xy=(0.40, 0.29),
        led_xy=(0.40, 0.38),
        switch_xy=(0.38, 0.51),
        lightbulb_xy=(0.47, 0.16),
        block_size={"red_block": 0.048, "blue_block": 0.052, "pink_block": 0.050},
        table_slots=tuple(_mirror(s) for s in _SLOTS),
    ),
    "C": SceneSpec(
        name="C",
        table_rgb=(0.40, 0.50, 0.62),
        table_texture="stripes",
        fixture_rgb=(0.90, 0.90, 0.92),
        slider_x=-0.03,
        drawer_xy=(0.43, 0.42),
        button_xy=(-0.38, 0.50),
        led_xy=(-0.47, 0.50),
        switch_xy=(-0.40, 0.29),
        lightbulb_xy=(-0.30, 0.08),
        block_size={"red_block": 0.054, "blue_block": 0.047, "pink_block": 0.050},
        table_slots=_SLOTS,
    ),
    "D": SceneSpec(
        name="D",
        table_rgb=(0.72, 0.68, 0.55),
        table_texture="speckle",
        fixture_rgb=(0.55, 0.35, 0.25),
        slider_x=-0.02,
        drawer_xy=(-0.42, 0.40),
        button_xy=(0.38, 0.50),
        led_xy=(0.47, 0.50),
        switch_xy=(0.40, 0.29),
        lightbulb_xy=(0.30, 0.08),
        block_size={"red_block": 0.052, "blue_block": 0.050, "pink_block": 0.046},
        table_slots=tuple(_mirror(s) for s in _SLOTS),
    ),
}


# Fixtures that ``random_layout`` moves, each with what moves along with it (the light a fixture drives).
JITTER_GROUPS = {"drawer": ("drawer_xy",), "button": ("button_xy", "led_xy"), "switch": ("switch_xy", "lightbulb_xy")}
# The same fixtures with each light in a group of its own (``random_layout(lights_apart=True)``).
LIGHTS_APART_GROUPS = {f.removesuffix("_xy"): (f,) for fields in JITTER_GROUPS.values() for f in fields}
JITTER_CLEARANCE = 0.10  # metres kept between fixtures of different groups (or their original distance if less)
JITTER_TRIES = 1000
MAX_JITTER = 0.15  # metres: keeps the side fixtures (|x| >= 0.38) clear of the blocks' slots (|x| <= 0.16)
# Where the scripted expert can still work a moved fixture (measured on a grid of positions in A and B,
# docs/results/2026-12-23-reachable-layouts.md); ``random_layout`` draws again outside. Nearer the robot than
# DRAWER_NEAREST_Y the open drawer's handle leaves the arm's workspace (y >= 0.05): close_drawer cannot hook
# it and open_drawer cannot pull it far enough (all failed at 0.34, all succeeded at 0.37). Beyond
# FIXTURE_FARTHEST_Y the arm meets the shelf when it presses the button or pushes the switch (0.55 succeeded,
# 0.60 failed). Beyond SWITCH_FARTHEST_X the switch's push starts outside the workspace (|x| <= 0.60):
# 0.50 succeeded, 0.55 failed.
DRAWER_NEAREST_Y = 0.37  # smallest y of the closed drawer tray's centre
FIXTURE_FARTHEST_Y = 0.55  # largest y of the button and of the switch
SWITCH_FARTHEST_X = 0.50  # largest |x| of the switch


def random_layout(spec: SceneSpec, rng: np.random.Generator, jitter: float = 0.0, swap: float = 0.0,
                  lights_apart: bool = False) -> SceneSpec:
    """A copy of ``spec`` (same name and look) with its fixtures rearranged at random.

    With probability ``swap`` the button and the switch trade places (the LED and the lightbulb, which
    only show their state and collide with nothing, stay). Then the drawer, the button (with its LED)
    and the switch (with its lightbulb) each shift by their own offset, drawn uniformly from
    [-jitter, jitter]^2 metres; offsets that bring two groups closer than ``JITTER_CLEARANCE`` (or than
    they stood, if nearer) are drawn again, and so are those that bring a fixture out of the scripted
    expert's reach (:func:`within_reach`). The sliding door's shelf and the blocks' table slots stay.

    ``lights_apart``: the LED and the lightbulb get offsets of their own instead of their fixture's
    (``LIGHTS_APART_GROUPS``), so that where a light stands says nothing of where its button or switch is
    (each scene puts its LED on another side of the button: +y in A and B, -x in C, +x in D).
    Not part of CALVIN: collection options of the built-in table (``robobert collect --fixture-jitter
    --fixture-swap --lights-apart``)."""
    if not (math.isfinite(jitter) and 0 <= jitter <= MAX_JITTER):
        raise ValueError(f"fixture jitter must be between 0 and {MAX_JITTER} m, got {jitter}")
    if not (math.isfinite(swap) and 0 <= swap <= 1):
        raise ValueError(f"fixture swap is a probability in [0, 1], got {swap}")
    if swap > 0 and rng.random() < swap:
        spec = dataclasses.replace(spec, button_xy=spec.switch_xy, switch_xy=spec.button_xy)
    if jitter == 0:
        return spec
    groups = LIGHTS_APART_GROUPS if lights_apart else JITTER_GROUPS
    base = {f: getattr(spec, f) for fields in groups.values() for f in fields}
    pairs = [(a, b, max(0.0, min(JITTER_CLEARANCE, math.dist(base[a], base[b]) - 1e-9)))
             for ga, fa in groups.items() for gb, fb in groups.items() if ga < gb
             for a in fa for b in fb]
    for _ in range(JITTER_TRIES):
        moved = {}
        for fields in groups.values():
            dx, dy = rng.uniform(-jitter, jitter, size=2)
            moved.update({f: (base[f][0] + float(dx), base[f][1] + float(dy)) for f in fields})
        if within_reach(moved) and all(math.dist(moved[a], moved[b]) >= need for a, b, need in pairs):
            return dataclasses.replace(spec, **moved)
    raise RuntimeError(f"scene {spec.name}: no fixture layout within {jitter} m kept the fixtures apart "
                       "and within reach")


def within_reach(fields: dict[str, tuple[float, float]]) -> bool:
    """Whether the scripted expert can work fixtures standing where ``fields`` puts them (``{"drawer_xy":
    (x, y), "button_xy": ..., "switch_xy": ...}``; others are ignored): DRAWER_NEAREST_Y,
    FIXTURE_FARTHEST_Y and SWITCH_FARTHEST_X. Every scene's own layout is."""
    drawer, button, switch = fields["drawer_xy"], fields["button_xy"], fields["switch_xy"]
    return (drawer[1] >= DRAWER_NEAREST_Y and button[1] <= FIXTURE_FARTHEST_Y and switch[1] <= FIXTURE_FARTHEST_Y
            and abs(switch[0]) <= SWITCH_FARTHEST_X)


def layout_fields(spec: SceneSpec) -> dict[str, list[float]]:
    """Where ``spec``'s movable fixtures stand: ``{"drawer_xy": [x, y], "button_xy": ..., ...}`` (JSON-ready)."""
    return {f: [float(v) for v in getattr(spec, f)] for fields in JITTER_GROUPS.values() for f in fields}


def with_layout(spec: SceneSpec, fields: dict) -> SceneSpec:
    """``spec`` with the fixtures where ``fields`` (:func:`layout_fields`) puts them; unknown names are refused."""
    known = {f for group in JITTER_GROUPS.values() for f in group}
    unknown = set(fields) - known
    if unknown:
        raise ValueError(f"unknown fixture fields {sorted(unknown)}; known: {sorted(known)}")
    return dataclasses.replace(spec, **{f: (float(v[0]), float(v[1])) for f, v in fields.items()})


def same_look(a: SceneSpec, b: SceneSpec) -> bool:
    """Whether ``a`` and ``b`` differ at most in where the jittered fixtures stand."""
    return dataclasses.replace(a, **{f: getattr(b, f) for fields in JITTER_GROUPS.values() for f in fields}) == b


def get_scene(name: str) -> SceneSpec:
    """The :class:`SceneSpec` of variant ``name`` ("A".."D"), or a ValueError naming the known ones."""
    key = name.upper().removeprefix("CALVIN_SCENE_").removeprefix("SCENE_")
    if key not in SCENES:
        raise ValueError(f"unknown scene {name!r}; known scenes: {', '.join(SCENES)}")
    return SCENES[key]


def parse_scenes(text: str) -> list[str]:
    """``"A,B,C"`` -> ``["A", "B", "C"]`` (validated)."""
    names = [s.strip() for s in text.split(",") if s.strip()]
    if not names:
        raise ValueError("no scene given")
    return [get_scene(n).name for n in names]
