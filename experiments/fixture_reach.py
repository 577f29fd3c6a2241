"""Where can the scripted expert work a fixture? A grid of positions, one fixture moved at a time.

For each (x, y) of the grid the scene's drawer, button or switch is moved there (the other fixtures stay
where the scene puts them), a random state suiting each of the fixture's tasks is imposed and the expert
runs the task's prerequisites and the task (noise-free). The table gives, per position, which tasks it
solved. Positions nearer than 10 cm to another fixture are skipped (the two bodies would overlap).

This measured the reach limits that ``robobert.sim.scenes.random_layout`` keeps moved fixtures within
(``DRAWER_NEAREST_Y``, ``FIXTURE_FARTHEST_Y``, ``SWITCH_FARTHEST_X``):

    python experiments/fixture_reach.py --scene A --fixture drawer --x 0.28,0.43,0.58 --y 0.30,0.34,0.37,0.40
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import platform

import numpy as np

FIXTURE_TASKS = {
    "drawer": ("open_drawer", "close_drawer"),
    "button": ("turn_on_led", "turn_off_led"),
    "switch": ("turn_on_lightbulb", "turn_off_lightbulb"),
}


def reach_grid(scene: str, fixture: str, points: list[tuple[float, float]], seed: int = 0,
               max_steps: int = 360) -> list[tuple[float, float, str, bool | None]]:
    """Run the expert on each of ``fixture``'s tasks with the fixture at each of ``points`` (x, y metres) in
    ``scene`` -> rows (x, y, task, solved); solved is None where the point was skipped (another fixture
    within 10 cm)."""
    from robobert.sim.env import PlayTableEnv
    from robobert.sim.experts import ScriptedExpert
    from robobert.sim.recorder import run_demo
    from robobert.sim.scenes import get_scene

    if fixture not in FIXTURE_TASKS:
        raise ValueError(f"unknown fixture {fixture!r}; known: {sorted(FIXTURE_TASKS)}")
    base = get_scene(scene)
    field = f"{fixture}_xy"
    others = [getattr(base, f"{f}_xy") for f in FIXTURE_TASKS if f != fixture]
    rng = np.random.default_rng(seed)
    rows = []
    with PlayTableEnv(scene, seed=seed, static_size=(32, 32), gripper_size=(32, 32)) as env:
        for x, y in points:
            if any(math.dist((x, y), o) < 0.10 for o in others):
                rows += [(x, y, task, None) for task in FIXTURE_TASKS[fixture]]
                continue
            env.set_layout(dataclasses.replace(base, **{field: (x, y)}))
            for task in FIXTURE_TASKS[fixture]:
                expert = ScriptedExpert(env, noise=0.0, seed=int(rng.integers(2**31)))
                ok, _ = run_demo(env, expert, task, rng, max_steps)
                rows.append((x, y, task, bool(ok)))
    return rows


def _floats(text: str) -> list[float]:
    return [float(v) for v in text.split(",") if v.strip()]


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", default="A")
    ap.add_argument("--fixture", choices=sorted(FIXTURE_TASKS), required=True)
    ap.add_argument("--x", type=_floats, required=True, help="comma-separated x positions (m)")
    ap.add_argument("--y", type=_floats, required=True, help="comma-separated y positions (m)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    rows = reach_grid(args.scene, args.fixture, [(x, y) for x in args.x for y in args.y], args.seed)
    print(f"machine: {platform.machine()} {platform.system()}, {os.cpu_count()} CPUs")
    print(f"scene {args.scene}, {args.fixture} moved; the expert (no noise) from a random state suiting each task")
    tasks = FIXTURE_TASKS[args.fixture]
    print("| x | y | " + " | ".join(tasks) + " |")
    print("|---:|---:|" + "---|" * len(tasks))
    for i in range(0, len(rows), len(tasks)):
        x, y = rows[i][:2]
        cells = ["skipped" if r[3] is None else ("solved" if r[3] else "FAILED") for r in rows[i:i + len(tasks)]]
        print(f"| {x:.2f} | {y:.2f} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
