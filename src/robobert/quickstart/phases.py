"""The quickstart's five phases (collect, convert, train, evaluate, report), each resumable and recorded in
``OUT/phases.json`` once finished: :func:`run_quickstart`, and the steps the ablation driver shares
(:func:`prepare_store`, :func:`train_policy`, :func:`evaluate_policy`)."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path
from typing import Any, Callable

from robobert.config import ConfigError
from robobert.files import RUN_CONFIG, atomic_write_json, copy_folder
from robobert.quickstart.budget import estimate_seconds, measured_speed, replan
from robobert.quickstart.config import QUICKSTART_CONFIG, QuickstartConfig, policy_config

PHASES = ("collect", "convert", "train", "evaluate", "report")
PHASES_FILE = "phases.json"


class Phases:
    """The record of finished phases (``OUT/phases.json``): name -> {"seconds": wall time, ...}."""

    def __init__(self, out: Path):
        self.path = out / PHASES_FILE
        self.done: dict[str, dict[str, Any]] = json.loads(self.path.read_text()) if self.path.is_file() else {}

    def finish(self, name: str, seconds: float, **extra: Any) -> None:
        self.done[name] = {"seconds": round(seconds, 1), **extra}
        atomic_write_json(self.path, self.done)


def _fmt(seconds: float) -> str:
    seconds = int(max(0, seconds))
    return f"{seconds // 60}m{seconds % 60:02d}s"


GROUNDING_FRAMES = "grounding_frames"  # the rendered grounding frames, beside the data folder and the store


def _paths(out: Path) -> dict[str, Path]:
    return {"data": out / "data", "store": out / "store", "run": out / "train", "eval": out / "eval",
            "policy": out / "policy"}


def run_quickstart(cfg: QuickstartConfig, progress: bool = True, log: Callable[[str], None] = print,
                   threads: int | None = None) -> dict[str, Any]:
    """Run (or resume) every phase into ``cfg.out``; returns ``OUT/results.json`` (summary, meta, quickstart).

    ``threads``: torch CPU threads of training, and of each evaluation worker (None: chosen from the
    free cores, :mod:`robobert.runtime.threads`; printed)."""
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    saved = out / QUICKSTART_CONFIG
    if saved.is_file():
        previous = QuickstartConfig.load(saved)
        if previous.to_dict() != cfg.to_dict():
            diff = {k: (v, cfg.to_dict()[k]) for k, v in previous.to_dict().items() if cfg.to_dict()[k] != v}
            raise ConfigError(f"{out} holds a quickstart with other settings {diff} (saved, given); "
                              f"re-run with the same options to resume, or pass another --out")
    cfg.save(saved)
    phases = Phases(out)
    paths = _paths(out)
    estimates = estimate_seconds(cfg)
    trained = cfg  # the training's own steps and speed: :func:`replan` once recording and conversion are done

    def train_phase() -> dict[str, Any]:
        policy_dir = train_policy(trained, paths["store"], paths["run"], paths["policy"], progress=progress,
                                  threads=threads)[0]
        return {"policy": policy_dir.name, "steps": [trained.steps_stage1, trained.steps_stage2],
                "speed": trained.speed}

    steps: dict[str, Callable[[], dict[str, Any]]] = {
        "collect": lambda: _collect(cfg, paths["data"], progress),
        "convert": lambda: _convert(paths["data"], paths["store"], progress),
        "train": train_phase,
        "evaluate": lambda: {"avg_len": evaluate_policy(cfg, paths["policy"], paths["eval"], progress,
                                                        threads=threads)["avg_len"]},
        "report": lambda: _report(cfg, out, paths, phases, log),
    }
    for i, name in enumerate(PHASES, 1):
        if name == "train" and name not in phases.done:  # a resumed training gets the same: phases.done is as then
            trained = replan(cfg, phases.done)
            if trained is not cfg:
                log(f"[robobert] recording and conversion ran at {trained.speed:.2f} x the reference machine's time "
                    f"(the probe guessed {cfg.speed:.2f}): training takes {trained.steps_stage1} + "
                    f"{trained.steps_stage2} steps (planned: {cfg.steps_stage1} + {cfg.steps_stage2})")
                estimates = estimate_seconds(trained)
            elif cfg.replan and measured_speed(cfg, phases.done) is None:
                log(f"[robobert] recording or conversion resumed after an interruption, so their time does not "
                    f"measure this machine: training keeps the plan's {cfg.steps_stage1} + {cfg.steps_stage2} steps")
        left = sum(estimates[p] for p in PHASES[i - 1:] if p not in phases.done)
        if name in phases.done and name != "report":
            log(f"[{i}/{len(PHASES)}] {name}: done earlier ({_fmt(phases.done[name]['seconds'])}), skipped")
            continue
        log(f"[{i}/{len(PHASES)}] {name}: about {_fmt(estimates[name])} (all phases left: about {_fmt(left)})")
        t0 = time.perf_counter()
        extra = steps[name]()
        phases.finish(name, time.perf_counter() - t0, **(extra or {}))
    return json.loads((out / "results.json").read_text())


def _collect(cfg: QuickstartConfig, data: Path, progress: bool) -> dict[str, Any]:
    from robobert.sim.recorder import CollectConfig, collect
    from robobert.sim.tasks import parse_tasks

    ccfg = CollectConfig(out=str(data), split="training", scenes=list(cfg.train_scenes),
                         tasks=parse_tasks(cfg.tasks), episodes_per_task=cfg.episodes_per_task,
                         follow_up_tasks=cfg.follow_up_tasks,
                         workers=cfg.workers, seed=cfg.seed, fixture_jitter=cfg.fixture_jitter,
                         fixture_swap=cfg.fixture_swap, random_looks=cfg.random_looks,
                         fixture_lights_apart=cfg.fixture_lights_apart and cfg.fixture_jitter > 0, **cfg.camera_sizes)
    resumed = data.is_dir() and any(data.iterdir())  # demonstrations recorded earlier are kept, not timed
    split = collect(ccfg, progress=progress)
    done = {"frames": len(list(split.glob("episode_*.npz"))), "resumed": resumed}
    if cfg.grounding_frames:
        from robobert.sim.grounding_frames import GroundingFramesConfig, render_grounding_frames

        gcfg = GroundingFramesConfig(scenes=list(cfg.train_scenes), frames=cfg.grounding_frames, seed=cfg.seed,
                                     workers=cfg.workers, lights_apart=cfg.fixture_lights_apart,
                                     static_size=(cfg.static_size, cfg.static_size),
                                     gripper_size=(cfg.gripper_size, cfg.gripper_size))
        done["grounding_frames"] = len(render_grounding_frames(gcfg, data.parent / GROUNDING_FRAMES, progress))
    return done


def _convert(data: Path, store_dir: Path, progress: bool) -> dict[str, Any]:
    from robobert.data import Store, convert, is_store

    resumed = store_dir.exists()
    if is_store(store_dir):  # converted earlier, the phase record was not written: reuse it
        store = Store(store_dir, verify=True)
    else:  # a fresh conversion, or the resume of an interrupted one
        store = convert(data / "training", store_dir, progress=progress)
    return {"frames": store.n_frames, "annotations": len(store.annotations), "resumed": resumed}


def prepare_store(cfg: QuickstartConfig, progress: bool = True) -> Path:
    """Collect (resumable) and convert the demonstrations ``cfg`` asks for into ``OUT/store``."""
    from robobert.data import is_store

    out = Path(cfg.out)
    if not is_store(out / "store"):
        _collect(cfg, out / "data", progress)
        _convert(out / "data", out / "store", progress)
    return out / "store"


def train_policy(cfg: QuickstartConfig, store: Path, run: Path, policy_dir: Path, recipe: str = "two-stage",
                 augment: Any = None, progress: bool = True, threads: int | None = None
                 ) -> tuple[Path, dict[str, float]]:
    """Train the ``tiny`` preset on ``store`` into ``run`` (resuming it if it exists); export to ``policy_dir``.
    Returns ``policy_dir`` and the last stage's final validation metrics (e.g. ``val/action_mse``).

    ``recipe`` "two-stage" runs ``steps_stage1`` + ``steps_stage2``; "direct" one stage of their sum.
    ``augment``: an AugmentConfig (default: the paper's, translation off, plus the mirror when
    ``cfg.mirror`` > 0).
    """
    from robobert.data import AugmentConfig, DataConfig
    from robobert.train import RunConfig, align_data_with_policy, load_run_config, train

    if (run / RUN_CONFIG).is_file():
        result = train(load_run_config(run), resume=True, progress=progress, threads=threads)
    else:
        if augment is None:
            augment = AugmentConfig(mixup=cfg.mixup) if cfg.augment else AugmentConfig.none()
            if cfg.mirror > 0:
                augment = augment.replace(mirror=True, mirror_prob=cfg.mirror)
        policy = policy_config(cfg)
        frames = Path(store).parent / GROUNDING_FRAMES if cfg.grounding_frames else None  # beside the store
        if frames is not None and not frames.is_dir():
            raise ConfigError(f"grounding_frames={cfg.grounding_frames} but {frames} (beside the store) does not "
                              f"exist: render them with `robobert grounding-frames {frames} --frames "
                              f"{cfg.grounding_frames}` or pass --grounding-frames 0")
        run_cfg = RunConfig(out=str(run), recipe=recipe, policy=policy,
                            data=DataConfig(path=str(store), augment=augment, boundary_repeats=cfg.boundary_repeats,
                                            grounding_frames=None if frames is None else str(frames)))

        def stage_train(stage, steps: int, seed: int, grounding_only: int = 0):
            """The stage's training: ``grounding_only`` pre-stage steps first, then ``steps`` of both losses,
            under one learning-rate schedule."""
            return stage.train.replace(steps=grounding_only + steps, batch_size=cfg.batch_size, seed=seed,
                                       lr=cfg.lr, warmup_steps=min(100, steps // 10),
                                       checkpoint_every=max(50, (grounding_only + steps) // 10),
                                       grounding_weight=cfg.grounding_weight, grounding_only_steps=grounding_only,
                                       proprio_dropout=cfg.proprio_dropout if cfg.proprio_dim else 0.0,
                                       instruction_contrast=cfg.instruction_contrast,
                                       grounding_frames=cfg.grounding_frames_per_batch if frames is not None else 0)

        pre = cfg.grounding_only_steps
        run_cfg.stage1.train = stage_train(run_cfg.stage1, cfg.steps_stage1, cfg.seed, pre)
        run_cfg.stage2.train = stage_train(run_cfg.stage2, cfg.steps_stage2, cfg.seed + 1)
        run_cfg.direct.train = stage_train(run_cfg.direct, cfg.steps_stage1 + cfg.steps_stage2, cfg.seed, pre)
        result = train(align_data_with_policy(run_cfg), progress=progress, threads=threads)
    if not result.completed or result.policy_dir is None:
        raise RuntimeError(f"training in {run} did not complete; re-run to resume")
    copy_folder(result.policy_dir, policy_dir)
    return policy_dir, dict(result.stages[-1].metrics)


def evaluate_policy(cfg: QuickstartConfig, policy_dir: Path, eval_dir: Path, progress: bool = True,
                    threads: int | None = None) -> dict[str, Any]:
    """CALVIN's long-horizon protocol on ``cfg.chains`` chains of the play table's ``cfg.eval_scene``;
    each of the ``cfg.workers`` workers gets ``threads`` torch threads (None: its share of the free cores)."""
    from robobert.evaluate.runner import EvalConfig, evaluate
    from robobert.runtime.threads import choose_threads

    choice = choose_threads(threads, workers=cfg.workers)
    print(f"[robobert] evaluation {choice.describe()}")
    ecfg = EvalConfig(env="playtable", scene=cfg.eval_scene, chains=cfg.chains, workers=cfg.workers,
                      max_steps=cfg.max_steps, video_chains=cfg.video_chains, policy="checkpoint",
                      checkpoint=str(policy_dir), seed=cfg.seed, torch_threads=choice.threads, **cfg.camera_sizes)
    return evaluate(ecfg, eval_dir, progress=progress)


def _report(cfg: QuickstartConfig, out: Path, paths: dict[str, Path], phases: Phases,
            log: Callable[[str], None]) -> dict[str, Any]:
    from robobert.evaluate.report import markdown_table

    eval_dir = paths["eval"]
    results = json.loads((eval_dir / "results.json").read_text())
    summary = results["summary"]
    results["quickstart"] = {"config": cfg.to_dict(),
                             "phase_seconds": {k: v["seconds"] for k, v in phases.done.items()},
                             "train_steps": phases.done.get("train", {}).get("steps")}
    atomic_write_json(out / "results.json", results)
    for name in ("success_by_length.png", "success_by_task.png"):
        if (eval_dir / name).is_file():
            shutil.copy2(eval_dir / name, out / name)
    for stage in ("stage1", "stage2"):
        curve = paths["run"] / stage / "loss_curve.png"
        if curve.is_file():
            shutil.copy2(curve, out / f"loss_curve_{stage}.png")
    videos = sorted((eval_dir / "videos").glob("*")) if (eval_dir / "videos").is_dir() else []
    for v in videos[:1]:
        shutil.copy2(v, out / f"rollout{v.suffix}")
    table = markdown_table(summary, title=f"RoboBERT tiny, trained on {','.join(cfg.train_scenes)}, "
                                          f"evaluated on unseen {cfg.eval_scene} (held-out sentences)")
    timing = "\n".join(f"| {k} | {_fmt(v['seconds'])} |" for k, v in phases.done.items())
    text = f"{table}\n\n| phase | wall time |\n|---|---|\n{timing}\n"
    (out / "results.md").write_text(text)
    log("\n" + text)
    log(f"outputs in {out}: policy/, results.json, results.md, success_by_length.png, success_by_task.png, "
        f"loss curves, rollout video")
    return {}

