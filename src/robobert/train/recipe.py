"""The recipes: ``stage1``, ``stage2``, ``two-stage`` and ``direct``, and ``train(run_cfg)``.

Run folder layout (``run_cfg.out``)::

    run_config.json         the full RunConfig (enough to resume: ``robobert train --out RUN --resume``)
    stage1/                 one folder per stage of the recipe:
        checkpoints/          step_XXXXXXX/{policy,state}, latest.json
        metrics.csv, loss_curve.png, tensorboard/
        policy/               the stage's final EMA policy (RoboBERTPolicy.from_pretrained)
        DONE.json             written last: the stage is complete
    stage2/                 (two-stage) starts from stage1/policy: weights only, fresh optimizer
    policy/                 the run's final policy: a copy of the last stage's policy/
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import sys
from pathlib import Path
from typing import Any

from robobert.config import STAGES, ConfigError
from robobert.files import LOCK_FILE, MARKER, RUN_CONFIG, FolderLock, copy_folder, describe_entries, is_owned, mark_owned
from robobert.runtime.threads import configure
from robobert.train.config import RunConfig, data_for_policy
from robobert.train.checkpoint import latest_checkpoint
from robobert.train.resume import check_length, check_resume, stage_length
from robobert.train.trainer import DONE, StageResult, run_stage

RUN_KIND = "training-run"


@dataclasses.dataclass
class TrainResult:
    """What :func:`train` did: the stages run (or skipped as already done) and the final policy."""

    out: Path
    stages: list[StageResult]
    policy_dir: Path | None
    completed: bool
    main_process: bool = True       # False on the other ranks of a multi-process (DDP) run


def align_data_with_policy(run_cfg: RunConfig) -> RunConfig:
    """A copy whose data config loads what its policy consumes (:func:`robobert.train.config.data_for_policy`)."""
    return run_cfg.replace(data=data_for_policy(run_cfg.data, run_cfg.policy))


def check_run_config(run_cfg: RunConfig) -> None:
    """Raise ConfigError when the data config cannot feed the policy config."""
    p, d = run_cfg.policy, run_cfg.data
    if p.proprio_dim > 0 and not d.use_proprio:
        raise ConfigError(f"the policy expects proprioception (proprio_dim={p.proprio_dim}); set data.use_proprio")


def make_accelerator(run_cfg: RunConfig, cpu: bool = False) -> Any:
    """An ``accelerate.Accelerator`` (device placement, DDP); autocast is applied per stage.

    Without a GPU the CPU is asked for explicitly: that is what makes Accelerate use gloo DDP when
    several CPU processes are launched (``torchrun --nproc_per_node N``)."""
    import torch
    from accelerate import Accelerator
    from accelerate.utils import DistributedDataParallelKwargs

    unused = any(run_cfg.stage(n).train.find_unused_parameters for n in run_cfg.stage_names())
    return Accelerator(cpu=cpu or not torch.cuda.is_available(), mixed_precision="no",
                       kwargs_handlers=[DistributedDataParallelKwargs(find_unused_parameters=unused)])


def _done_result(name: str, folder: Path) -> StageResult:
    info = json.loads((folder / DONE).read_text())
    return StageResult(name, folder, folder / "policy", int(info["steps"]), True, None,
                       dict(info.get("validation") or {}), float(info.get("samples_per_s", float("nan"))),
                       float(info.get("data_wait_share", float("nan"))))


def load_run_config(out: str | Path) -> RunConfig:
    """The RunConfig saved in a run folder (what ``--resume`` continues), with ``out`` set to that
    folder (a run folder that was moved continues where it is now)."""
    path = Path(out) / RUN_CONFIG
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: {out} is not a robobert training run (nothing to resume)")
    return RunConfig.load(path).replace(out=str(out))


def is_run_folder(out: Path) -> bool:
    """Whether ``out`` is a training run folder this tool wrote (its marker, or a run_config.json)."""
    return is_owned(out, RUN_KIND) or (out / RUN_CONFIG).is_file()


def _own_entries(out: Path) -> list[Path]:
    """What a training run writes into its folder (stage folders, run_config.json, the policy's files)."""
    names = [RUN_CONFIG, MARKER, *STAGES]
    own = [out / n for n in names if (out / n).exists()]
    policy = out / "policy"
    if policy.is_dir():
        own += [p for p in policy.iterdir() if p.is_file()]
    return own


def _has_trained(out: Path) -> bool:
    """Whether the run folder ``out`` holds anything trained: a checkpoint, a finished stage, a policy."""
    return (out / "policy" / "model.safetensors").is_file() or any(
        any((out / n / "checkpoints").glob("step_*")) or (out / n / DONE).is_file() for n in STAGES)


def _prepare_fresh_run(out: Path, overwrite: bool) -> None:
    """Before a new run writes into ``out``: refuse a run folder or any non-empty folder unless
    ``overwrite``; with it, remove what an earlier run wrote and say what goes. Entries a run does not
    write (``policy/eval-*/``, a user's files) are never removed."""
    if not out.exists():
        return
    if not out.is_dir():
        raise ConfigError(f"{out} exists and is not a folder")
    entries = [p for p in out.iterdir() if p.name != LOCK_FILE]
    if not entries:
        return
    ours = is_run_folder(out)
    quiet = False
    if ours and not overwrite and not _has_trained(out):  # a run that stopped before its first checkpoint:
        overwrite = quiet = True                              # nothing trained to lose, start it anew
    if not overwrite:
        if ours:
            raise ConfigError(f"{out} holds a training run ({describe_entries(out)}): continue it with --resume, "
                              "start another run folder, or pass --overwrite to replace its checkpoints and policy")
        raise ConfigError(f"{out} is not empty and is not a training run ({describe_entries(out)}): use another "
                          "run folder, or pass --overwrite to train into it anyway")
    own = _own_entries(out)
    if own and not quiet:
        print(f"--overwrite: deleting {', '.join(str(p.relative_to(out)) for p in own)} in {out}", file=sys.stderr)
    for p in own:
        if p.is_dir():
            shutil.rmtree(p)
        else:
            p.unlink()
    kept = [p for p in out.rglob("*") if p.is_file() and p.name != LOCK_FILE]
    if kept:
        print(f"--overwrite: keeping {len(kept)} file(s) this run does not write ({describe_entries(out)})",
              file=sys.stderr)


def _keep_finished_stages(saved: RunConfig, run_cfg: RunConfig, out: Path, report: bool) -> RunConfig:
    """``run_cfg`` with the stage configs of finished stages that a resume skips put back as saved, so
    that run_config.json keeps recording what they were trained with (options such as --lr apply to
    every stage; on a finished one they would change nothing). Says so when it puts one back; a changed
    length of a finished stage that is not the last is refused here, before anything is written."""
    names = run_cfg.stage_names()
    kept = {}
    for name in names:
        folder = out / name
        if name not in saved.stage_names() or run_cfg.stage(name) == saved.stage(name) or not (folder / DONE).is_file():
            continue
        if _stage_done(folder, run_cfg.stage(name), name == names[-1], name):  # raises on a refused length
            kept[name] = saved.stage(name)
            if report:
                print(f"note: {name} is finished; the changed settings apply only to the stages still to train",
                      file=sys.stderr)
    return run_cfg.replace(**kept) if kept else run_cfg


def _stage_done(folder: Path, stage: Any, last: bool, name: str) -> bool:
    """Whether a finished stage is skipped on resume: yes unless its length changed. A changed length
    continues the stage from its final checkpoint when it is the recipe's last stage; earlier stages
    cannot change (the next stage already started from them)."""
    if not ((folder / DONE).is_file() and (folder / "policy").is_dir()):
        return False
    try:
        info = json.loads((folder / DONE).read_text())
    except (OSError, ValueError):
        return False
    recorded = info.get("length")
    now = stage_length(stage.train)
    if recorded is None:  # written by an earlier version: only a step count to compare
        same = stage.train.epochs is not None or int(info.get("steps", -1)) == stage.train.resolve_steps(0).steps
    else:
        same = {k: recorded.get(k) for k in now} == now
    if same:
        return True
    if not last:
        raise ConfigError(f"{name} is finished with length {recorded or info.get('steps')}; its length cannot change "
                          f"to {now} on resume because the next stage started from it: start a new run folder")
    return False


def train(run_cfg: RunConfig, *, resume: bool = False, stop_after: int | None = None, progress: bool = True,
          cpu: bool = False, accelerator: Any | None = None, overwrite: bool = False,
          threads: int | None = None) -> TrainResult:
    """Run ``run_cfg``'s recipe into ``run_cfg.out``; the function the CLI and the quickstart call.

    ``resume``: stages with ``DONE.json`` are skipped, an unfinished stage continues from its newest
    checkpoint. ``stop_after``: stop (checkpointed, resumable) after that many optimizer steps in
    this call, over all stages. ``cpu``: train on the CPU even when a GPU is present. ``threads``:
    torch CPU threads per process (None: one per free core, re-checked during the run; printed).

    A new run (``resume=False``) refuses a folder holding a run or anything else unless ``overwrite``
    (which removes only what a run writes, saying so). A resume may change what
    :mod:`robobert.train.resume` allows and refuses the rest. The folder is locked while training:
    a second training on it fails at once (:class:`robobert.files.FolderBusyError`).
    """
    check_run_config(run_cfg)
    out = Path(run_cfg.out)
    accelerator = accelerator or make_accelerator(run_cfg, cpu=cpu)
    main = accelerator.is_main_process
    choice = configure(threads, workers=accelerator.num_processes, log=print if main else None)
    saved = out / RUN_CONFIG
    lock = FolderLock(out, "training")
    if resume and saved.is_file():
        run_cfg = _keep_finished_stages(RunConfig.load(saved).replace(out=str(out)), run_cfg, out, report=main)
    if main:
        if resume and saved.is_file():  # refused changes are refused before anything is written
            check_resume(RunConfig.load(saved).replace(out=str(out)), run_cfg, str(saved))
            for name in run_cfg.stage_names():
                found = latest_checkpoint(out / name / "checkpoints")
                if found is not None and run_cfg.stage(name).train.epochs is None:
                    check_length(found, name, run_cfg.stage(name).train.resolve_steps(0).steps)
        elif not resume:
            _prepare_fresh_run(out, overwrite)
        lock.acquire()
    try:
        if main:
            mark_owned(out, RUN_KIND)
            run_cfg.save(saved)
        accelerator.wait_for_everyone()
        return _run_recipe(run_cfg, out, accelerator, resume, stop_after, progress, choice)
    finally:
        lock.release()


def _run_recipe(run_cfg: RunConfig, out: Path, accelerator: Any, resume: bool, stop_after: int | None,
                progress: bool, threads: Any = None) -> TrainResult:
    results: list[StageResult] = []
    previous: Path | None = None
    budget = stop_after
    names = run_cfg.stage_names()
    for name in names:
        stage = run_cfg.stage(name)
        folder = out / name
        if resume and _stage_done(folder, stage, name == names[-1], name):
            results.append(_done_result(name, folder))
            previous = folder / "policy"
            continue
        init = Path(stage.init_from) if stage.init_from else (previous if name == "stage2" else None)
        if name == "stage2" and init is None:
            raise ConfigError("stage 2 needs a stage-1 policy to start from: set stage2.init_from (--init-from)")
        if init is not None and not (init / "config.json").is_file():
            raise FileNotFoundError(f"stage {name} starts from {init}, which is not a policy folder "
                                    f"(no config.json); pass the policy/ folder of a finished stage 1")
        result = run_stage(name, run_cfg, folder, accelerator, init_from=init, resume=resume,
                           stop_after=budget, progress=progress, threads=threads)
        results.append(result)
        if not result.completed:
            return TrainResult(out, results, None, False, accelerator.is_main_process)
        if budget is not None:
            done_now = result.step - (result.resumed_from or 0)
            budget = max(0, budget - done_now)
            if budget == 0 and name != run_cfg.stage_names()[-1]:
                return TrainResult(out, results, None, False, accelerator.is_main_process)
        previous = result.policy_dir
    final = out / "policy"
    if accelerator.is_main_process and previous is not None:
        copy_folder(previous, final, keep_others=True)  # evaluations written into it (policy/eval-*/) stay
    accelerator.wait_for_everyone()
    return TrainResult(out, results, final, True, accelerator.is_main_process)
