"""Success rate of a checkpoint on single subtasks of the play table, from random states suiting each task.

CALVIN's chains only give one attempt at their first subtask each, spread over all tasks; this
script attempts chosen tasks many times, which separates "the closed loop cannot do this task at
all" from "it does it sometimes". Each trial draws a random symbolic state in which the task can be
done (the recorder's ``prepare_state``; place / stack / unstack first have the scripted expert lift
or stack a block), resets the policy and rolls it out for at most ``--max-steps`` steps with the
task's held-out evaluation sentence (``--sentence standard``: the task name with spaces).
Trials are seeded, so two checkpoints meet the same states. Prints one row per task and the machine.
For a task that names a block (lift_red_block_table, push_blue_block_right, ...) the failed trials
are also traced: how close the gripper came to that block (median over failures), in how many it
closed the gripper within 3 cm of it, and in how many it came nearer to another block than to it.
Every failed trial is also traced to where the gripper first went down (below ``DESCENT_Z``): the
fixture or block nearest to that point in the table plane, or "nothing" when none is within
``DESCENT_RADIUS`` (``first_descent``), which tells a policy that goes to the wrong thing from one
that goes to an empty spot (e.g. to where another scene has the button).

    python experiments/single_task.py runs/quickstart/policy --scene A --tasks open_drawer --trials 20

``--move button=0.40,0.29`` (repeatable; button, led, switch, lightbulb, drawer) runs the trials with
that fixture moved (``PlayTableEnv.set_layout``), to ask whether a policy goes to a fixture it sees
or to a place it remembers. ``--readout`` (a policy whose head is given the readout's target) checks, at every
plan, whether the readout is on the task's object (``ReadoutTrace``); ``--action-steps TA`` re-plans after TA
actions instead of the policy's ``n_action_steps``.

``--after expert`` (or ``policy``) first runs one random other task, so that the trial starts where that task left
the arm, as every subtask after a chain's first does; ``--then rise`` or ``neutral`` raises the hand or resets the
arm in between, which tells the scene's state apart from the arm's pose as the cause of a failure:

    python experiments/single_task.py runs/quickstart/policy --scene D --tasks open_drawer --trials 12 --after expert
"""

from __future__ import annotations

import argparse
import os
from collections import Counter
import platform
import time
from pathlib import Path


def block_approach(trace: list, target: int, grasp_radius: float = 0.03) -> tuple[float, bool, bool]:
    """One rollout's trace -> (closest tcp-to-target distance in m, gripper closed (action < 0) within
    ``grasp_radius`` of the target at some step, came closer to another block than to the target)."""
    import numpy as np

    dists = np.array([np.linalg.norm(blocks - tcp, axis=1) for tcp, _, blocks in trace])  # (steps, 3)
    closed = np.array([grip < 0 for _, grip, _ in trace])
    others = np.delete(dists, target, axis=1)
    return (float(dists[:, target].min()), bool((closed & (dists[:, target] < grasp_radius)).any()),
            bool(others.min() < dists[:, target].min()))


PRIOR_DRAWS = 20  # states drawn per trial at most until a prior task is done (--after)
DESCENT_Z = 0.08  # m above the table: the neutral pose holds the gripper at 0.25, fixtures and blocks reach 0.06
DESCENT_RADIUS = 0.08  # m in the table plane: farther from every fixture and block is "nothing"


def descent_step(trace: list) -> int | None:
    """Index of the first step of ``trace`` whose tcp is below DESCENT_Z after having been above it (a trial that
    starts low, where another task ended, has to rise first), None when it never goes down."""
    above = next((i for i, (tcp, _, _) in enumerate(trace) if tcp[2] >= DESCENT_Z), None)
    if above is None:
        return None
    return next((i for i, (tcp, _, _) in enumerate(trace) if i > above and tcp[2] < DESCENT_Z), None)


def place_distance(place, xy) -> float:
    """Distance in the table plane from ``xy`` to a place: a point ``(x, y)`` or a segment ``((x0, y0), (x1, y1))``."""
    import numpy as np

    place, xy = np.asarray(place, dtype=float), np.asarray(xy, dtype=float)
    if place.ndim == 1:
        return float(np.linalg.norm(place - xy))
    a, b = place
    t = np.clip(np.dot(xy - a, b - a) / max(float(np.dot(b - a, b - a)), 1e-12), 0.0, 1.0)
    return float(np.linalg.norm(a + t * (b - a) - xy))


def first_descent(trace: list, places: dict, blocks: tuple[str, ...]) -> str:
    """Name of the fixture or block nearest (in x, y) to where the trace first goes below DESCENT_Z,
    "nothing" when none is within DESCENT_RADIUS, "none" when the gripper never goes down.
    ``places`` are the fixtures' table places (points or segments, :func:`place_distance`), ``blocks`` name the
    trace's blocks in order."""
    import numpy as np

    i = descent_step(trace)
    if i is None:
        return "none"
    tcp, _, block_pos = trace[i]
    names = list(places) + list(blocks)
    dist = np.array([place_distance(places[n], tcp[:2]) for n in places]
                    + [place_distance(b[:2], tcp[:2]) for b in block_pos])
    return names[int(np.argmin(dist))] if dist.min() <= DESCENT_RADIUS else "nothing"


def scene_places(scene) -> dict:
    """Table places of a SceneSpec's fixtures the gripper acts on: the button's centre, the drawer by where the
    fingers hook between the closed tray and its handle bar, the shelf by its centre, and the switch by the
    segment along x that its knob travels, widened by the closed fingers either side (the hand comes down
    beside the knob to push it, 9 cm from the switch's centre)."""
    from robobert.sim.assets import SWITCH_KNOB
    from robobert.sim.experts import FINGER_HALF, drawer_hook
    from robobert.sim.scenes import SLIDER_Y, SWITCH_RANGE

    (sx, sy), half = scene.switch_xy, SWITCH_RANGE / 2 + SWITCH_KNOB[0] / 2 + FINGER_HALF
    return {"button": scene.button_xy, "switch": ((sx - half, sy), (sx + half, sy)),
            "drawer": drawer_hook(scene.drawer_xy), "slider": (scene.slider_x, SLIDER_Y)}


def describe_place(place) -> str:
    """``(0.38, 0.50)`` for a point, ``(0.31..0.49, 0.29)`` for a segment along x."""
    import numpy as np

    place = np.asarray(place, dtype=float)
    if place.ndim == 1:
        return "({:.2f}, {:.2f})".format(*place)
    (x0, y0), (x1, y1) = place
    return f"({x0:.2f}..{x1:.2f}, {y0:.2f})" if abs(y0 - y1) < 1e-9 else f"({x0:.2f}, {y0:.2f})-({x1:.2f}, {y1:.2f})"


def draw_prior(state, target: str, rng, exclude: tuple[str, ...] = ()) -> str | None:
    """A task to run before ``target`` from the symbolic ``state``, uniformly among the play table's tasks that
    can be attempted in it and after which ``target`` still can (never ``target`` itself nor one of ``exclude``);
    None when there is none."""
    from robobert.task_model import PLAYTABLE

    def keeps_target(task: str) -> bool:
        after = PLAYTABLE.next_states(state, task)
        return bool(after) and all(PLAYTABLE.can_attempt(s, target) for s in after)

    options = [t for t in PLAYTABLE.task_order if t != target and t not in exclude and keeps_target(t)]
    return options[int(rng.integers(len(options)))] if options else None


RISE_STEPS = 30


def rise(env) -> None:
    """Move a PlayTableEnv's hand straight up (relative action +z, gripper as commanded) until it reaches the
    neutral pose's height, for at most RISE_STEPS steps."""
    import numpy as np

    from robobert.sim.robot import NEUTRAL_TCP

    for _ in range(RISE_STEPS):
        if env.get_info()["robot"]["tcp_pos"][2] >= NEUTRAL_TCP[2] - 0.005:
            break
        env.step(np.array([0, 0, 1, 0, 0, 0, env.gripper_action], dtype=np.float32))


def end_pose(robot: dict) -> tuple[float, bool]:
    """Where a task left the hand, from an info's ``robot`` entry: (tcp height in m, gripper closed (action < 0))."""
    return float(robot["tcp_pos"][2]), bool(robot["gripper_action"] < 0)


MOVABLE = ("button", "led", "switch", "lightbulb", "drawer")


def moved_layout(scene, moves: list[str]):
    """SceneSpec ``scene`` with fixtures moved (``["switch=0.2,0.1", ...]``, x,y in m), for
    ``PlayTableEnv.set_layout``; ``scene`` itself when nothing moves."""
    import dataclasses

    changes = {}
    for move in moves:
        key, _, xy = move.partition("=")
        try:
            x, y = (float(v) for v in xy.split(","))
        except ValueError:
            raise SystemExit(f"--move {move!r}: expected FIXTURE=X,Y with X, Y in metres") from None
        if key not in MOVABLE:
            raise SystemExit(f"--move {move!r}: the fixture must be one of {', '.join(MOVABLE)}")
        changes[f"{key}_xy"] = (x, y)
    return dataclasses.replace(scene, **changes) if changes else scene


class ReadoutTrace:
    """Where the policy's grounding readout puts the task's object at each plan, against the object's true
    pixel (``robobert.sim.objects.frame_labels`` of the state the plan sees). Wraps ``policy.fuse``: the last
    ``2 * P * n_cam`` entries of the newest frame's condition (before proprio) are the readout's positions in
    ``[-1, 1]``, camera by camera P of them: the target's (``GroundingConfig.condition = "target"``, P = 1), then
    the gripper's (``"target+gripper"``, P = 2; its error is reported too). A trial's error per camera is the
    median over its plans in which the object is in view, and its first plan's (the arm still at its start:
    nothing occludes the object yet, and the approach follows it); the table gives the median over trials,
    successes and failures apart."""

    def __init__(self, policy, sim, sizes: dict) -> None:
        cfg = policy.config
        if cfg.grounding.condition not in ("target", "target+gripper"):
            raise SystemExit(f"--readout needs a policy whose head is given the target's position "
                             f"(grounding.condition 'target' or 'target+gripper'), this one has "
                             f"{cfg.grounding.condition!r}")
        self.cfg, self.sim, self.sizes, self.fuse = cfg, sim, sizes, policy.fuse
        self.per_cam = cfg.grounding.positions_per_camera()
        self.plans: list = []
        self.rows: dict = {}
        self.near: dict = {}
        policy.fuse = self._traced

    def _traced(self, *a, **kw):
        import numpy as np

        from robobert.sim.objects import frame_labels
        from robobert.task_model import GRIPPER, OBJECTS, task_object

        cond = self.fuse(*a, **kw)
        cfg, n = self.cfg, 2 * self.per_cam * len(self.cfg.cameras)
        row = cond.reshape(cfg.n_obs_steps, -1)[-1].float().cpu().numpy()
        where = row[len(row) - cfg.proprio_dim - n: len(row) - cfg.proprio_dim].reshape(len(cfg.cameras), -1, 2)
        labels = frame_labels(self.sim.spec, self.sim.scene_obs(), self.sim.robot_obs(), self.sizes)
        objects = [task_object(self.task)] + ([OBJECTS.index(GRIPPER)] if self.per_cam == 2 else [])
        errs = []
        for j, k in enumerate(objects):  # the target's column per camera, then the gripper's
            for cam, xy in zip(cfg.cameras, where[:, j]):
                h, w = self.sizes[cam]
                px = np.array([(xy[0] + 1) / 2 * w, (xy[1] + 1) / 2 * h])
                lab = labels[cam]
                errs.append(float(np.hypot(*(px - lab[k, :2]))) if lab[k, 2] > 0 else np.nan)
                if j == 0 and not self.plans and cam == "rgb_static":  # the first plan: the readout's nearest object
                    dist = np.where(lab[:, 2] > 0, np.hypot(*(lab[:, :2] - px).T), np.inf)
                    dist[OBJECTS.index(GRIPPER)] = np.inf
                    self.nearest = OBJECTS[int(np.argmin(dist))]
        self.plans.append(errs)
        return cond

    def start(self, task: str) -> None:
        from robobert.task_model import task_object

        if task_object(task) < 0:
            raise SystemExit(f"--readout: {task} names no object")
        self.task, self.plans, self.nearest = task, [], "-"

    def finish(self, task: str, success: bool) -> None:
        import warnings

        import numpy as np

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # a camera that never saw the object: nan
            plans = np.array(self.plans, dtype=float).reshape(len(self.plans), -1)
            errs = np.concatenate([plans[0, :len(self.cfg.cameras)], np.nanmedian(plans, axis=0)])
        self.rows.setdefault(task, {True: [], False: []})[bool(success)].append(errs)
        self.near.setdefault(task, {True: Counter(), False: Counter()})[bool(success)][self.nearest] += 1

    def table(self) -> str:
        import warnings

        import numpy as np

        def cell(trials, c):
            vals = [t[c] for t in trials if np.isfinite(t[c])]
            return f"{np.median(vals):.1f} ({len(vals)})" if vals else "-"

        cams = self.cfg.cameras
        heads = [f"{c} {when}" for when in ("first plan", "all plans") for c in cams]
        if self.per_cam == 2:
            heads += [f"gripper {c} all plans" for c in cams]
        lines = ["readout of the task's object (and the gripper's), px from its true pixel: at the first plan, and "
                 "the trial's median over all plans; median over trials (in which it was in view), successes / "
                 "failures:",
                 "| task | " + " | ".join(heads) + " |", "|---|" + "---:|" * len(heads)]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            for task, by in self.rows.items():
                lines.append(f"| {task} | " + " | ".join(f"{cell(by[True], c)} / {cell(by[False], c)}"
                                                         for c in range(len(heads))) + " |")
        lines.append("the object nearest to the static readout at the first plan, successes / failures:")
        for task, by in self.near.items():
            lines.append(f"{task}: " + " / ".join(", ".join(f"{n} {c}" for n, c in by[ok].most_common()) or "-"
                                                  for ok in (True, False)))
        return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoint", help="policy folder (config.json + model.safetensors), or 'expert' for the "
                                      "scripted experts (a check of the harness: they should solve every trial)")
    p.add_argument("--scene", default="A")
    p.add_argument("--move", action="append", default=[], metavar="FIXTURE=X,Y",
                   help="move a fixture of the scene for these trials (repeatable)")
    p.add_argument("--tasks", required=True, help="comma-separated task names")
    p.add_argument("--trials", type=int, default=10, help="attempts per task")
    p.add_argument("--max-steps", type=int, default=360)
    p.add_argument("--sentence", choices=["eval", "standard"], default="eval")
    p.add_argument("--static-size", type=int, default=96, help="static camera side, as the training data's")
    p.add_argument("--gripper-size", type=int, default=84)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--grounding-window", type=int, default=None, metavar="R",
                   help="read the policy's grounding maps within R cells of their peaks (default: as saved)")
    p.add_argument("--action-steps", type=int, default=None, metavar="TA",
                   help="execute TA actions of each planned chunk before re-planning (default: the policy's "
                        "n_action_steps); fewer re-plan more often, closing the loop tighter")
    p.add_argument("--readout", action="store_true",
                   help="(a policy whose head follows the readout, grounding.condition 'target' or "
                        "'target+gripper') at every plan, "
                        "compare the readout's position of the task's object with its true pixel, per camera")
    p.add_argument("--after", choices=["none", "expert", "policy"], default="none",
                   help="before each trial, run one random other task (one after which the trial's task can still "
                        "be done) by the scripted expert or by the policy itself, as in a chain: does the task fail "
                        "after another one, and after whose? A trial whose prior task fails is drawn again (at most "
                        f"{PRIOR_DRAWS} times)")
    p.add_argument("--then", choices=["stay", "rise", "neutral"], default="stay",
                   help="(with --after) what happens to the arm between the prior task and the trial: it stays where "
                        "the prior task left it (as in a chain), rises straight up to the neutral pose's height "
                        f"keeping its gripper and yaw (at most {RISE_STEPS} steps), or is put back in the neutral "
                        "pose with the gripper open (the scene keeps its state): which part of where the prior task "
                        "left the arm the trial fails from")
    p.add_argument("--save-traces", default=None, metavar="FILE.json",
                   help="write every trial's trace (task, success, prior task, tcp xyz, gripper action, yaw and the "
                        "three blocks' positions per step)")
    p.add_argument("--points", action="store_true",
                   help="after the table, list where each failed trial first went down (x, y in m)")
    args = p.parse_args()

    import numpy as np
    import torch

    from robobert.evaluate.envs import PlayTableEvalEnv
    from robobert.evaluate.policies import CheckpointPolicy, ExpertPolicy
    from robobert.evaluate.rollout import run_subtask
    from robobert.sim.experts import ScriptedExpert
    from robobert.sim.recorder import prepare_state, run_expert_tasks
    from robobert.sim.scenes import BLOCKS, get_scene
    from robobert.sim.symbolic import task_state
    from robobert.sim.tasks import check_task, named_block, standard_sentence

    class TrialEnv(PlayTableEvalEnv):
        """The evaluation env whose scene is set up by the recorder's state sampler, not a chain;
        ``trace`` keeps (tcp position (3,), gripper action, block positions (3 blocks in BLOCKS order, 3))
        per step, read from the step's info."""

        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            self.trace: list = []
            self.yaws: list = []  # tcp yaw (rad) per step, beside the trace

        def get_obs(self):
            return self.env.get_obs()

        def step(self, action):
            out = super().step(action)
            robot, blocks = out[3]["robot"], out[3]["blocks"]
            self.trace.append((np.asarray(robot["tcp_pos"]), float(robot["gripper_action"]),
                               np.array([blocks[b]["pos"] for b in BLOCKS])))
            self.yaws.append(float(robot["tcp_euler"][2]))
            return out

        def eval_sentence(self, task: str) -> str:
            return standard_sentence(task) if args.sentence == "standard" else super().eval_sentence(task)

    if args.then != "stay" and args.after == "none":
        raise SystemExit("--then acts between a prior task and the trial: give --after expert or --after policy")
    if args.readout and args.after == "policy":
        raise SystemExit("--readout traces the trial's task only: it cannot be combined with --after policy")
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    for task in tasks:
        check_task(task)
    if args.checkpoint != "expert" and not Path(args.checkpoint).is_dir():
        raise SystemExit(f"{args.checkpoint} is not a policy folder")
    torch.set_num_threads(args.threads)
    layout = moved_layout(get_scene(args.scene), args.move)
    env = TrialEnv(scene=args.scene, seed=args.seed, static_size=(args.static_size, args.static_size),
                   gripper_size=(args.gripper_size, args.gripper_size))
    if layout != env.env.spec:
        env.env.set_layout(layout)
    policy = ExpertPolicy.for_env(env) if args.checkpoint == "expert" else CheckpointPolicy.from_pretrained(args.checkpoint)
    if args.grounding_window is not None and args.checkpoint != "expert":
        policy.policy.set_readout_window(args.grounding_window)
    if args.action_steps is not None and args.checkpoint != "expert":
        policy.policy.config = policy.policy.config.replace(n_action_steps=args.action_steps)
    expert = ScriptedExpert(env.env)
    readout = ReadoutTrace(policy.policy, env.env, {"rgb_static": (args.static_size,) * 2,
                                                   "rgb_gripper": (args.gripper_size,) * 2}) if args.readout else None

    print(f"machine: {platform.machine()} {platform.system()}, {os.cpu_count()} CPUs, torch {torch.__version__}")
    if args.grounding_window is not None:
        print(f"grounding readout window: {args.grounding_window}")
    if args.action_steps is not None:
        print(f"actions executed per plan: {args.action_steps}")
    print(f"checkpoint: {args.checkpoint}, scene {args.scene}{' with ' + ', '.join(args.move) if args.move else ''}, "
          f"{args.trials} trials per task, "
          f"{args.sentence} sentences, at most {args.max_steps} steps")
    if args.after != "none":
        print(f"each trial after one random other task, done by the {'scripted expert' if args.after == 'expert' else 'policy'}"
              + {"stay": "", "rise": ", then the hand rises straight up", "neutral": ", then the arm is put back in its "
                 "neutral pose"}[args.then])
    print("| task | successes | trials | mean steps of a success | failures: closest approach to the block "
          "(median) | failures: gripper closed within 3 cm of it | failures: nearer another block | "
          "failures: first went down at | wall time |")
    print("|---|---:|---:|---:|---:|---:|---:|---|---:|")
    places = scene_places(layout)
    total, points, priors, saved = 0, {}, {}, []
    for k, task in enumerate(tasks):
        named = named_block(task)
        wins, steps, misses, descents, t0 = 0, [], [], [], time.perf_counter()
        for trial in range(args.trials):
            for draw in range(PRIOR_DRAWS):
                rng = np.random.default_rng([args.seed, k, trial] + ([draw] if draw else []))
                torch.manual_seed(args.seed * 100_003 + trial)
                pre = prepare_state(env.env, task, rng)
                if not run_expert_tasks(env.env, expert, pre, args.max_steps)[0]:
                    raise RuntimeError(f"the scripted expert failed a prerequisite ({', '.join(pre)}) of {task}")
                if args.after == "none":
                    break
                prior = draw_prior(task_state(env.env.get_info()), task, rng)
                if prior is None:
                    continue
                if args.after == "expert":
                    ok = run_expert_tasks(env.env, expert, [prior], args.max_steps)[0]  # a failure: drawn again
                else:
                    ok = run_subtask(env, policy, prior, args.max_steps).success
                left = end_pose(env.env.get_info()["robot"])
                if ok and args.then == "rise":
                    rise(env.env)
                elif ok and args.then == "neutral":
                    env.env.reset_robot()
                by = priors.setdefault(task, {"failed": 0, "done": []})
                if ok and expert.feasible(task):
                    by["done"].append((prior, *left))
                    break
                by["failed"] += 1
            else:
                raise RuntimeError(f"no prior task done before {task} in {PRIOR_DRAWS} draws")
            env.trace, env.yaws = [], []
            if readout is not None:
                readout.start(task)
            result = run_subtask(env, policy, task, args.max_steps)
            saved.append({"task": task, "trial": trial, "success": result.success,
                          "prior": prior if args.after != "none" else None,
                          "tcp": [[round(float(v), 4) for v in tcp] for tcp, _, _ in env.trace],
                          "gripper": [float(g) for _, g, _ in env.trace], "yaw": [round(y, 4) for y in env.yaws],
                          "blocks": [np.round(np.asarray(b), 4).tolist() for _, _, b in env.trace]})
            if readout is not None:
                readout.finish(task, result.success)
            wins += result.success
            if result.success:
                steps.append(result.steps)
            else:
                descents.append(first_descent(env.trace, places, BLOCKS))
                if args.points:
                    i = descent_step(env.trace)
                    points.setdefault(task, []).append("never" if i is None else
                                                       "({:.2f}, {:.2f})".format(*env.trace[i][0][:2]))
                if named:
                    misses.append(block_approach(env.trace, BLOCKS.index(named)))
        total += wins
        mean_steps = f"{np.mean(steps):.0f}" if steps else "-"
        if misses:
            near = f"{100 * np.median([m[0] for m in misses]):.1f} cm"
            closed = f"{sum(m[1] for m in misses)} / {len(misses)}"
            other = f"{sum(m[2] for m in misses)} / {len(misses)}"
        else:
            near = closed = other = "-"
        went = ", ".join(f"{n} {c}" for n, c in Counter(descents).most_common())
        print(f"| {task} | {wins} | {args.trials} | {mean_steps} | {near} | {closed} | {other} | {went or '-'} | "
              f"{time.perf_counter() - t0:.0f} s |", flush=True)
    print(f"all tasks: {total} / {args.trials * len(tasks)}")
    if readout is not None:
        print(readout.table())
    if args.save_traces:
        import json

        Path(args.save_traces).write_text(json.dumps({"scene": args.scene, "after": args.after,
                                                      "fixtures": {n: np.asarray(p).tolist() for n, p in places.items()},
                                                      "trials": saved}))
    if priors:
        print(f"the prior tasks: how often the {args.after} failed one (the trial drawn again), and where the done ones "
              "left the hand:")
        for task, by in priors.items():
            done = by["done"]
            print(f"{task}: {by['failed']} prior failed; done: {', '.join(p for p, _, _ in done)}; hand height "
                  f"{np.median([z for _, z, _ in done]):.3f} m (median), gripper closed {sum(c for *_, c in done)} / "
                  f"{len(done)}")
    if args.points:
        print("fixtures (x, y): " + ", ".join(f"{n} {describe_place(p)}" for n, p in places.items()))
        for task, where in points.items():
            print(f"{task}: failures first went down at {', '.join(where)}")
    env.close()


if __name__ == "__main__":
    main()
