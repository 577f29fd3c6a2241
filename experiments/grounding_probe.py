"""Does a policy's vision encoder know where each object is, in a scene it was not trained on?

Frames are recorded in ``--scene`` (default D) with the scripted expert doing each of ``--tasks``
(``--demos`` times, every ``--every``-th frame kept), with their object labels (``robobert.sim.objects``)
and each task's held-out evaluation sentence as the instruction. The readout is the policy's own
grounding head (``--readout head``, the default when it has one) or a linear readout fitted on the
*frozen* tokens of the training store's frames (``--readout fit``, the only choice for a policy trained
without the objective): the same per-camera linear cell scores and soft-argmax as the grounding head,
trained for ``--fit-steps`` on ``--fit-frames`` frames of the training scenes. The table gives, per object
and camera, the median and 90th-percentile pixel error (at the recorded image size) over the frames where
the object is in view, and the same for the object each frame's instruction names.

    python experiments/grounding_probe.py runs/quickstart --scene D              # a quickstart or train folder
    python experiments/grounding_probe.py POLICY_DIR --store STORE --readout fit  # a policy folder + its store
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

DEFAULT_TASKS = ("turn_on_led,turn_off_led,turn_on_lightbulb,turn_off_lightbulb,open_drawer,close_drawer,"
                 "move_slider_left,move_slider_right,lift_red_block_table,lift_blue_block_table,lift_pink_block_table")


def resolve(target: Path, store: str | None) -> tuple[Path, str, tuple[str, ...]]:
    """-> (policy folder, training store, training scenes) of a run folder (``run_config.json`` or
    ``train/run_config.json`` beside ``policy/``) or of a policy folder given with ``store``."""
    from robobert.train.config import RunConfig
    from robobert.files import finished_run

    run = finished_run(target)
    if run is not None:
        cfg = RunConfig.load(run[0])
        return run[1], store or cfg.data.path, tuple(cfg.data.scenes)
    if (target / "config.json").is_file():
        if store is None:
            raise SystemExit(f"{target} is a policy folder: pass --store (the store it was trained on)")
        return target, store, ()
    raise SystemExit(f"{target}: neither a run folder (run_config.json + policy/) nor a policy folder (config.json)")


def record_still(scene: str, tasks: list[str], n: int, sizes: dict[str, tuple[int, int]], seed: int,
                 jitter: float, swap: float) -> dict:
    """``n`` still frames of ``scene`` in random arm poses and object states (robobert.sim.grounding_frames,
    the scene's own colours), its fixtures moved by up to ``jitter`` m and the button and the switch traded
    with probability ``swap``; each frame's instruction is a random task's held-out sentence. Same keys as
    :func:`record_frames`."""
    from robobert.sim.env import PlayTableEnv
    from robobert.sim.grounding_frames import random_frame
    from robobert.sim.scenes import get_scene
    from robobert.sim.tasks import eval_sentence
    from robobert.task_model import task_object

    out = {"images": {c: [] for c in sizes}, "labels": {c: [] for c in sizes}, "sentences": [], "tasks": [],
           "target": []}
    rng = np.random.default_rng(seed)
    with PlayTableEnv(scene, seed=seed, static_size=sizes["rgb_static"], gripper_size=sizes["rgb_gripper"]) as env:
        for _ in range(n):
            images, labels = random_frame(env, get_scene(scene), rng, jitter, swap, sizes)
            task = tasks[int(rng.integers(len(tasks)))]
            for c in sizes:
                out["images"][c].append(images[c])
                out["labels"][c].append(labels[c])
            out["sentences"].append(eval_sentence(task))
            out["tasks"].append(task)
            out["target"].append(task_object(task))
    return {"images": {c: np.stack(v) for c, v in out["images"].items()},
            "labels": {c: np.stack(v) for c, v in out["labels"].items()}, "sentences": out["sentences"],
            "tasks": out["tasks"], "target": np.array(out["target"], dtype=np.int64)}


def record_frames(scene: str, tasks: list[str], demos: int, every: int, sizes: dict[str, tuple[int, int]],
                  seed: int) -> dict:
    """Expert demonstrations in ``scene`` -> {"images": {cam: (F, H, W, 3)}, "labels": {cam: (F, K, 3)},
    "sentences": [F], "tasks": [F], "target": (F,)}."""
    from robobert.sim.env import PlayTableEnv
    from robobert.sim.experts import ScriptedExpert
    from robobert.sim.objects import frame_labels
    from robobert.task_model import task_object
    from robobert.sim.recorder import run_demo
    from robobert.sim.tasks import eval_sentence

    out = {"images": {c: [] for c in sizes}, "labels": {c: [] for c in sizes}, "sentences": [], "tasks": [],
           "target": []}
    rng = np.random.default_rng(seed)
    with PlayTableEnv(scene, seed=seed, static_size=sizes["rgb_static"], gripper_size=sizes["rgb_gripper"]) as env:
        for task in tasks:
            for _ in range(demos):
                expert = ScriptedExpert(env, noise=0.05, seed=int(rng.integers(2**31)))
                count = [0]

                def keep(obs, task=task):
                    if count[0] % every == 0:
                        labels = frame_labels(env.spec, obs["scene_obs"], obs["robot_obs"], sizes)
                        for c in sizes:
                            out["images"][c].append(obs["rgb_obs"][c])
                            out["labels"][c].append(labels[c])
                        out["sentences"].append(eval_sentence(task))
                        out["tasks"].append(task)
                        out["target"].append(task_object(task))
                    count[0] += 1

                run_demo(env, expert, task, rng, 360, on_step=lambda a, obs, info: keep(obs), on_start=keep)
    return {"images": {c: np.stack(v) for c, v in out["images"].items()},
            "labels": {c: np.stack(v) for c, v in out["labels"].items()},
            "sentences": out["sentences"], "tasks": out["tasks"], "target": np.array(out["target"])}


def save_frames(path: Path, frames: dict) -> None:
    """Keep recorded probe frames for other policies (the same frames, no second recording)."""
    arrays = {f"images_{c}": v for c, v in frames["images"].items()}
    arrays.update({f"labels_{c}": v for c, v in frames["labels"].items()})
    np.savez(path, **arrays, target=frames["target"], sentences=np.array(frames["sentences"]),
             tasks=np.array(frames["tasks"]))


def load_frames(path: Path, sizes: dict[str, tuple[int, int]]) -> dict:
    with np.load(path, allow_pickle=False) as z:
        frames = {"images": {c: z[f"images_{c}"] for c in sizes}, "labels": {c: z[f"labels_{c}"] for c in sizes},
                  "target": z["target"], "sentences": [str(s) for s in z["sentences"]],
                  "tasks": [str(t) for t in z["tasks"]]}
    for c, size in sizes.items():
        if tuple(frames["images"][c].shape[1:3]) != size:
            raise SystemExit(f"{path}: {c} frames are {frames['images'][c].shape[1:3]}, the store's {size}")
    return frames


def encode(policy, images: dict[str, np.ndarray], sentences: list[str], batch: int = 64) -> tuple[dict, tuple]:
    """Frozen tokens ``{cam: (F, N, D)}`` of single frames ``{cam: (F, H, W, 3)}`` under their instructions,
    and the connector's ``(queries (F, Lq, d), mask (F, Lq))`` of those instructions (padded to the longest)."""
    import torch

    parts: dict[str, list] = {c: [] for c in images}
    language: list[tuple] = []
    n = len(sentences)
    with torch.no_grad():
        for i in range(0, n, batch):
            queries, mask = policy.connector(*policy.encode_instructions(sentences[i:i + batch]))
            language.append((queries.float(), mask))
            frames = {c: torch.from_numpy(np.ascontiguousarray(x[i:i + batch]))[:, None] for c, x in images.items()}
            tokens = policy.encode_images(frames, policy.vision_film(queries, mask))
            for c, t in tokens.items():
                parts[c].append(t[:, 0].float())
    width = max(q.shape[1] for q, _ in language)
    queries = torch.cat([torch.nn.functional.pad(q, (0, 0, 0, width - q.shape[1])) for q, _ in language])
    masks = torch.cat([torch.nn.functional.pad(m, (0, width - m.shape[1])) for _, m in language])
    return {c: torch.cat(v) for c, v in parts.items()}, (queries, masks)


def training_frames(store_path: str, scenes: tuple[str, ...], n: int, seed: int) -> dict:
    """``n`` labelled frames of the training store (annotated rows of ``scenes``), with their sentences."""
    from robobert.data.labels import label_key
    from robobert.data.store import Store
    from robobert.task_model import OBJECTS, task_object

    store = Store(store_path)
    if tuple(store.objects) != OBJECTS:
        raise SystemExit(f"{store_path}: the store has no object labels of the play table's objects "
                         f"(objects: {list(store.objects)}); convert a play-table recording made with this version")
    anns = [a for a in store.annotations if not scenes or any(a.scene and a.scene.endswith(s) for s in scenes)]
    rng = np.random.default_rng(seed)
    picks = [(anns[i], int(rng.integers(anns[i].start, anns[i].end + 1))) for i in rng.integers(len(anns), size=n)]
    rows = np.array([r for _, r in picks])
    order = np.argsort(rows)
    rows, picks = rows[order], [picks[i] for i in order]
    cams = tuple(c for c in store.cameras if label_key(c) in store.keys)
    return {"images": {c: np.asarray(store.array(c)[rows]) for c in cams},
            "labels": {c: np.asarray(store.array(label_key(c))[rows]) for c in cams},
            "sentences": [a.sentence for a, _ in picks], "target": np.array([task_object(a.task) for a, _ in picks])}


def fit_readout(tokens: dict, frames: dict, n_objects: int, steps: int, seed: int):
    """A fresh :class:`~robobert.policy.grounding.GroundingHead` fitted (Adam) on frozen ``tokens``."""
    import torch

    from robobert.policy.grounding import GroundingHead

    torch.manual_seed(seed)
    cams = tuple(tokens)
    dim = next(iter(tokens.values())).shape[-1]
    head = GroundingHead(dim, cams, n_objects)
    opt = torch.optim.Adam(head.parameters(), lr=1e-2)
    sizes = {c: tuple(frames["images"][c].shape[1:3]) for c in cams}
    labels = {c: torch.from_numpy(frames["labels"][c])[:, None] for c in cams}
    target = torch.from_numpy(frames["target"])
    n = len(target)
    gen = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        idx = torch.randint(n, (min(256, n),), generator=gen)
        loss = head.loss({c: tokens[c][idx, None] for c in cams}, {c: labels[c][idx] for c in cams}, sizes,
                         target[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
    return head.eval()


def pixel_errors(head, encoded: tuple[dict, tuple], frames: dict) -> dict:
    """``{cam: (errors (F, K + 1) pixels, seen (F, K + 1) bool)}``; column K: the instruction's object.
    ``encoded``: what :func:`encode` returns."""
    import torch

    tokens, language = encoded
    out = {}
    with torch.no_grad():
        where = head.locate({c: t[:, None] for c, t in tokens.items()}, language)  # used by a head that chooses
    for cam, xy in where.items():
        h, w = frames["images"][cam].shape[1:3]
        pred = xy[:, 0].numpy() * np.array([w, h])
        lab = frames["labels"][cam]
        t = frames["target"]
        own = lab[np.arange(len(t)), np.clip(t, 0, None)]
        own_seen = (own[:, 2] == 1) & (t >= 0)
        truth = np.concatenate([lab[..., :2], own[:, None, :2]], axis=1)
        seen = np.concatenate([lab[..., 2] == 1, own_seen[:, None]], axis=1)
        out[cam] = (np.linalg.norm(pred - truth, axis=-1), seen)
    return out


def table(errors: dict, objects: tuple[str, ...], sizes: dict) -> tuple[str, dict]:
    names = [*objects, "instruction's object"]
    cams = list(errors)
    head = "| object | " + " | ".join(f"{c} ({sizes[c][1]} px) median / p90 / n" for c in cams) + " |"
    lines = [head, "|---|" + "---|" * len(cams)]
    data = {}
    for k, name in enumerate(names):
        cells = []
        for cam in cams:
            err, seen = errors[cam]
            e = err[seen[:, k], k]
            if len(e):
                med, p90 = float(np.median(e)), float(np.percentile(e, 90))
                cells.append(f"{med:.1f} / {p90:.1f} / {len(e)}")
            else:
                med = p90 = float("nan")
                cells.append("- / - / 0")
            data.setdefault(name, {})[cam] = {"median": med, "p90": p90, "n": int(len(e))}
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines), data


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("target", type=Path, help="a run folder (quickstart or robobert train) or a policy folder")
    ap.add_argument("--scene", default="D", help="the scene the frames are recorded in (unseen in training)")
    ap.add_argument("--store", default=None, help="the training store (default: the run's data.path)")
    ap.add_argument("--readout", choices=("auto", "head", "fit"), default="auto",
                    help="the policy's grounding head, or a linear readout fitted on frozen tokens (auto: head if any)")
    ap.add_argument("--tasks", default=DEFAULT_TASKS)
    ap.add_argument("--demos", type=int, default=2, help="expert demonstrations per task")
    ap.add_argument("--every", type=int, default=4, help="keep every n-th frame of a demonstration")
    ap.add_argument("--fit-frames", type=int, default=1500)
    ap.add_argument("--fit-steps", type=int, default=400)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", type=Path, default=None, help="also write the figures as JSON here")
    ap.add_argument("--still", type=int, default=0, metavar="N",
                    help="probe N still frames in random arm poses and object states instead of expert demonstrations")
    ap.add_argument("--still-jitter", type=float, default=0.0, metavar="METRES",
                    help="with --still: move the scene's fixtures by up to this much (default 0: its own layout)")
    ap.add_argument("--still-swap", type=float, default=0.0, metavar="PROB",
                    help="with --still: trade the button and the switch with this probability (default 0)")
    ap.add_argument("--grounding-window", type=int, default=None, metavar="R",
                    help="read the policy's own head within R cells of each map's peak (default: as saved)")
    ap.add_argument("--frames", type=Path, default=None,
                    help="an .npz of recorded probe frames: loaded when it exists (same sizes), else written")
    args = ap.parse_args(argv)

    import torch

    from robobert.data.store import Store
    from robobert.policy import RoboBERTPolicy
    from robobert.sim.tasks import check_task
    from robobert.task_model import OBJECTS

    torch.set_num_threads(args.threads)
    policy_dir, store_path, scenes = resolve(args.target, args.store)
    policy = RoboBERTPolicy.from_pretrained(policy_dir).eval()
    if args.grounding_window is not None:
        policy.set_readout_window(args.grounding_window)
    store = Store(store_path)
    cams = tuple(c for c in policy.config.cameras if c in ("rgb_static", "rgb_gripper"))
    if set(cams) != {"rgb_static", "rgb_gripper"}:
        raise SystemExit(f"the probe records the play table's two cameras; the policy uses {policy.config.cameras}")
    sizes = {c: tuple(int(v) for v in store.array(c).shape[1:3]) for c in cams}
    try:
        tasks = [check_task(t.strip()) for t in args.tasks.split(",") if t.strip()]
    except ValueError as e:
        raise SystemExit(str(e)) from None
    readout = args.readout if args.readout != "auto" else ("head" if policy.grounding is not None else "fit")
    if readout == "head" and policy.grounding is None:
        raise SystemExit(f"{policy_dir}: the policy has no grounding head; use --readout fit")
    t0 = time.perf_counter()
    if args.frames is not None and args.frames.is_file():
        frames = load_frames(args.frames, sizes)
    elif args.still:
        frames = record_still(args.scene, tasks, args.still, sizes, args.seed, args.still_jitter, args.still_swap)
        if args.frames is not None:
            save_frames(args.frames, frames)
    else:
        frames = record_frames(args.scene, tasks, args.demos, args.every, sizes, args.seed)
        if args.frames is not None:
            save_frames(args.frames, frames)
    t_record = time.perf_counter() - t0
    if readout == "fit":
        train_frames = training_frames(store_path, scenes, args.fit_frames, args.seed)
        head = fit_readout(encode(policy, train_frames["images"], train_frames["sentences"])[0], train_frames,
                           len(OBJECTS), args.fit_steps, args.seed)
    else:
        if tuple(policy.config.grounding.objects) != OBJECTS:
            raise SystemExit(f"the policy's grounding head names {policy.config.grounding.objects}, not {OBJECTS}")
        head = policy.grounding
    errors = pixel_errors(head, encode(policy, frames["images"], frames["sentences"]), frames)
    text, data = table(errors, OBJECTS, sizes)
    from robobert.policy.precision import cpu_model

    cpu = cpu_model()
    what = (f"in random still poses (fixtures moved by up to {args.still_jitter} m, swap {args.still_swap})" if args.still
            else f"of {len(tasks)} tasks x {args.demos} demos")
    print(f"grounding probe: {args.target} in scene {args.scene}, readout {readout}, {len(frames['tasks'])} frames "
          f"{what} (recorded in {t_record:.0f} s)")
    print(f"machine: {cpu}, {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}")
    print(text)
    if args.json:
        args.json.write_text(json.dumps({"target": str(args.target), "scene": args.scene, "readout": readout,
                                         "frames": len(frames["tasks"]), "errors": data}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
