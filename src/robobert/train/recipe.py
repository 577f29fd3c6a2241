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
import os
import shutil
from pathlib import Path
from typing import Any

from robobert.config import ConfigError
from robobert.train.config import RunConfig
from robobert.train.trainer import DONE, StageResult, run_stage

RUN_CONFIG = "run_config.json"


@dataclasses.dataclass
class TrainResult:
    """What :func:`train` did: the stages run (or skipped as already done) and the final policy."""

    out: Path
    stages: list[StageResult]
    policy_dir: Path | None
    completed: bool
    main_process: bool = True       # False on the other ranks of a multi-process (DDP) run


def align_data_with_policy(run_cfg: RunConfig) -> RunConfig:
    """A copy whose data config cuts windows for this policy: its cameras, To, T and proprioception,
    with images shrunk to the policy's input sizes as samples are made (``DataConfig.image_sizes``)."""
    p = run_cfg.policy
    sizes = {c: p.vision.size_for(c) for c in p.cameras if p.vision.size_for(c) is not None}
    data = run_cfg.data.replace(cameras=tuple(p.cameras), n_obs_steps=p.n_obs_steps, horizon=p.horizon,
                                use_proprio=p.proprio_dim > 0, image_sizes=sizes)
    return run_cfg.replace(data=data)


def check_run_config(run_cfg: RunConfig) -> None:
    """Raise ConfigError when the data config cannot feed the policy config."""
    p, d = run_cfg.policy, run_cfg.data
    missing = [c for c in p.cameras if c not in d.cameras]
    if missing:
        raise ConfigError(f"the policy needs camera(s) {missing} that data.cameras {list(d.cameras)} lacks")
    if d.n_obs_steps != p.n_obs_steps or d.horizon != p.horizon:
        raise ConfigError(f"data windows (n_obs_steps={d.n_obs_steps}, horizon={d.horizon}) differ from the "
                          f"policy's (n_obs_steps={p.n_obs_steps}, horizon={p.horizon})")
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


def _copy_policy(src: Path, dst: Path) -> None:
    tmp = dst.with_name(f".tmp-{dst.name}")
    if tmp.exists():
        shutil.rmtree(tmp)
    shutil.copytree(src, tmp)
    if dst.exists():
        shutil.rmtree(dst)
    os.replace(tmp, dst)


def _done_result(name: str, folder: Path) -> StageResult:
    info = json.loads((folder / DONE).read_text())
    return StageResult(name, folder, folder / "policy", int(info["steps"]), True, None,
                       dict(info.get("validation") or {}), float(info.get("samples_per_s", float("nan"))),
                       float(info.get("data_wait_share", float("nan"))))


def load_run_config(out: str | Path) -> RunConfig:
    """The RunConfig saved in a run folder (what ``--resume`` continues)."""
    path = Path(out) / RUN_CONFIG
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: {out} is not a robobert training run (nothing to resume)")
    return RunConfig.load(path)


def train(run_cfg: RunConfig, *, resume: bool = False, stop_after: int | None = None, progress: bool = True,
          cpu: bool = False, accelerator: Any | None = None, threads: int | None = None) -> TrainResult:
    """Run ``run_cfg``'s recipe into ``run_cfg.out``; the function the CLI and the quickstart call.

    ``resume``: stages with ``DONE.json`` are skipped, an unfinished stage continues from its newest
    checkpoint. ``stop_after``: stop (checkpointed, resumable) after that many optimizer steps in
    this call, over all stages. ``cpu``: train on the CPU even when a GPU is present. ``threads``:
    torch CPU threads per process (None: one per free core, re-checked during the run; printed).
    """
    from robobert.runtime.threads import configure

    check_run_config(run_cfg)
    out = Path(run_cfg.out)
    accelerator = accelerator or make_accelerator(run_cfg, cpu=cpu)
    choice = configure(threads, workers=accelerator.num_processes,
                       log=print if accelerator.is_main_process else None)
    saved = out / RUN_CONFIG
    if resume and saved.is_file() and RunConfig.load(saved).to_dict() != run_cfg.to_dict():
        raise ConfigError(f"{saved} differs from the configuration given: resume with the saved one "
                          f"(robobert train --out {out} --resume) or start a new run folder")
    if accelerator.is_main_process:
        out.mkdir(parents=True, exist_ok=True)
        run_cfg.save(saved)
    accelerator.wait_for_everyone()
    results: list[StageResult] = []
    previous: Path | None = None
    budget = stop_after
    for name in run_cfg.stage_names():
        stage = run_cfg.stage(name)
        folder = out / name
        if resume and (folder / DONE).is_file() and (folder / "policy").is_dir():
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
                           stop_after=budget, progress=progress, threads=choice)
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
        _copy_policy(previous, final)
    accelerator.wait_for_everyone()
    return TrainResult(out, results, final, True, accelerator.is_main_process)
