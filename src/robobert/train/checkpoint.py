"""Training checkpoints: the exported policy plus everything needed to continue the run exactly.

Layout of one checkpoint (``<stage>/checkpoints/step_0000100/``)::

    policy/                   the EMA weights, ``save_pretrained`` -> ``RoboBERTPolicy.from_pretrained``
    state/model.safetensors   the raw (non-EMA) weights being optimised (a frozen text encoder is left
                              out: building the policy reloads it from its reference, as in policy/)
    state/ema.safetensors     the EMA shadow weights (same rule)
    state/optimizer.safetensors + trainer.json["optimizer"]   AdamW moments and param groups
    state/rng_rank<r>.safetensors + trainer.json["rng"][r]    torch (CPU, CUDA), numpy, python RNGs
    state/trainer.json        step, data position, scheduler, EMA count, extra metadata

Nothing is pickled. A checkpoint is written into a temporary folder, fsync'd and renamed into place
(:func:`robobert.files.install_folder`), then ``checkpoints/latest.json`` is replaced atomically, so a process killed at any moment leaves the
previous checkpoint intact and ``latest.json`` always names a complete one.
"""

from __future__ import annotations

import dataclasses
import json
import random
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from robobert.files import STAGING_PREFIX, atomic_write_json, install_folder, staging_folder
from robobert.train.ema import EMA
from robobert.train.sampler import DataPosition

LATEST = "latest.json"
STATE_FORMAT = 1


class CheckpointError(RuntimeError):
    """A checkpoint is missing, incomplete or does not match the run being resumed."""


@dataclasses.dataclass
class ResumeState:
    """What :func:`load_checkpoint` hands back besides the tensors it restored in place."""

    step: int
    position: DataPosition
    extra: dict[str, Any]
    path: Path


def step_dir_name(step: int) -> str:
    return f"step_{step:07d}"


def _saveable(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """CPU, contiguous tensors with no two sharing storage (safetensors refuses shared storage)."""
    out: dict[str, torch.Tensor] = {}
    seen: set[tuple[int, int]] = set()
    for k, v in state.items():
        t = v.detach().to("cpu").contiguous()
        key = (t.untyped_storage().data_ptr(), t.storage_offset()) if t.numel() else (id(t), 0)
        if key in seen:
            t = t.clone()
        seen.add(key)
        out[k] = t
    return out


def _load_tensors(path: Path) -> dict[str, torch.Tensor]:
    if not path.is_file():
        raise CheckpointError(f"checkpoint file missing: {path}")
    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError) as e:
        raise CheckpointError(f"{path} is not a readable safetensors file ({e}); the checkpoint is corrupt") from e


def reloaded_prefixes(model: torch.nn.Module) -> tuple[str, ...]:
    """Weight-name prefixes a checkpoint leaves out because building the policy reloads them exactly:
    a frozen text encoder comes from its reference (hub id or folder), as ``save_pretrained`` does."""
    text_cfg = getattr(getattr(model, "config", None), "text", None)
    encoder = getattr(model, "text_encoder", None)
    if text_cfg is None or encoder is None or getattr(text_cfg, "trainable", True):
        return ()
    return () if any(p.requires_grad for p in encoder.parameters()) else ("text_encoder.",)


def _without(state: dict[str, torch.Tensor], prefixes: tuple[str, ...]) -> dict[str, torch.Tensor]:
    return {k: v for k, v in state.items() if not k.startswith(prefixes)} if prefixes else state


# ----------------------------------------------------------------------------------------- RNG

def capture_rng(extra_generators: dict[str, torch.Generator] | None = None) -> tuple[dict, dict[str, torch.Tensor]]:
    """(JSON-able numpy/python states, tensors of torch CPU / CUDA / extra generator states)."""
    tensors = {"torch_cpu": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        for i, s in enumerate(torch.cuda.get_rng_state_all()):
            tensors[f"torch_cuda_{i}"] = s
    for name, g in (extra_generators or {}).items():
        tensors[f"gen_{name}"] = g.get_state()
    np_state = np.random.get_state()
    py_state = random.getstate()
    meta = {
        "numpy": [np_state[0], np_state[1].tolist(), int(np_state[2]), int(np_state[3]), float(np_state[4])],
        "python": [py_state[0], list(py_state[1]), py_state[2]],
    }
    return meta, tensors


def restore_rng(meta: dict, tensors: dict[str, torch.Tensor],
                extra_generators: dict[str, torch.Generator] | None = None) -> None:
    torch.set_rng_state(tensors["torch_cpu"])
    cuda = sorted((k for k in tensors if k.startswith("torch_cuda_")), key=lambda k: int(k.rsplit("_", 1)[1]))
    if cuda and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([tensors[k] for k in cuda])
    for name, g in (extra_generators or {}).items():
        key = f"gen_{name}"
        if key not in tensors:
            raise CheckpointError(f"the checkpoint has no state for the {name!r} random generator")
        g.set_state(tensors[key])
    n = meta["numpy"]
    np.random.set_state((n[0], np.asarray(n[1], dtype=np.uint32), n[2], n[3], n[4]))
    p = meta["python"]
    random.setstate((p[0], tuple(p[1]), p[2]))


# ----------------------------------------------------------------------------------- optimizer

def _optimizer_to_flat(optimizer: torch.optim.Optimizer) -> tuple[dict, dict[str, torch.Tensor]]:
    sd = optimizer.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for idx, st in sd["state"].items():
        for k, v in st.items():
            if torch.is_tensor(v):
                tensors[f"{idx}.{k}"] = v
            else:
                scalars.setdefault(str(idx), {})[k] = v
    groups = [{k: (list(v) if isinstance(v, tuple) else v) for k, v in g.items()} for g in sd["param_groups"]]
    return {"param_groups": groups, "scalars": scalars}, tensors


def _optimizer_from_flat(meta: dict, tensors: dict[str, torch.Tensor]) -> dict:
    state: dict[int, dict[str, Any]] = {}
    for key, v in tensors.items():
        idx, name = key.split(".", 1)
        state.setdefault(int(idx), {})[name] = v
    for idx, st in meta["scalars"].items():
        state.setdefault(int(idx), {}).update(st)
    groups = [{k: (tuple(v) if k == "betas" else v) for k, v in g.items()} for g in meta["param_groups"]]
    return {"state": state, "param_groups": groups}


def _scheduler_meta(scheduler: Any) -> dict:
    sd = scheduler.state_dict()
    return {k: v for k, v in sd.items() if k != "lr_lambdas" and _jsonable(v)}


def _jsonable(v: Any) -> bool:
    try:
        json.dumps(v)
        return True
    except (TypeError, ValueError):
        return False


# ------------------------------------------------------------------------------------ save/load

def latest_checkpoint(root: str | Path) -> Path | None:
    """The newest complete checkpoint under ``root`` (``latest.json`` first, else the highest step)."""
    root = Path(root)
    pointer = root / LATEST
    if pointer.is_file():
        try:
            name = json.loads(pointer.read_text())["path"]
            cand = root / name
            if (cand / "state" / "trainer.json").is_file():
                return cand
        except (json.JSONDecodeError, KeyError, TypeError):
            pass
    steps = sorted(p for p in root.glob("step_*") if (p / "state" / "trainer.json").is_file())
    return steps[-1] if steps else None


def save_checkpoint(root: str | Path, step: int, *, model: torch.nn.Module, ema: EMA,
                    optimizer: torch.optim.Optimizer, scheduler: Any, position: DataPosition,
                    accelerator: Any, extra: dict[str, Any] | None = None, keep: int = 2,
                    generators: dict[str, torch.Generator] | None = None) -> Path:
    """Write the checkpoint of ``step`` atomically; every process must call it (collective).

    ``model`` is the unwrapped raw policy. Returns the final folder. Older step folders beyond the
    ``keep`` most recent ones are removed after the new one is in place.
    """
    root = Path(root)
    final = root / step_dir_name(step)
    tmp = root / f"{STAGING_PREFIX}{final.name}"
    rank, main = accelerator.process_index, accelerator.is_main_process
    if main:
        root.mkdir(parents=True, exist_ok=True)
        for stale in root.glob(f"{STAGING_PREFIX}step_*"):  # left by a save that was killed, at any step
            shutil.rmtree(stale, ignore_errors=True)
        (staging_folder(final) / "state").mkdir()
    accelerator.wait_for_everyone()
    rng_meta, rng_tensors = capture_rng(generators)
    save_file(_saveable(rng_tensors), str(tmp / "state" / f"rng_rank{rank}.safetensors"))
    atomic_write_json(tmp / "state" / f"rng_rank{rank}.json", rng_meta)
    if main:
        ema.model.save_pretrained(tmp / "policy")
        skip = reloaded_prefixes(model)
        save_file(_saveable(_without(model.state_dict(), skip)), str(tmp / "state" / "model.safetensors"))
        save_file(_saveable(_without(ema.state_dict(), skip)), str(tmp / "state" / "ema.safetensors"))
        opt_meta, opt_tensors = _optimizer_to_flat(optimizer)
        save_file(_saveable(opt_tensors), str(tmp / "state" / "optimizer.safetensors"))
    accelerator.wait_for_everyone()
    if main:
        trainer = {
            "format": STATE_FORMAT,
            "step": int(step),
            "position": position.to_dict(),
            "world_size": accelerator.num_processes,
            "ema_updates": ema.num_updates,
            "optimizer": opt_meta,
            "scheduler": _scheduler_meta(scheduler),
            "extra": extra or {},
        }
        atomic_write_json(tmp / "state" / "trainer.json", trainer)
        install_folder(tmp, final)
        atomic_write_json(root / LATEST, {"path": final.name, "step": int(step)})
        olds = sorted(p for p in root.glob("step_*") if p != final)
        for old in olds[: max(0, len(olds) - (keep - 1))]:
            shutil.rmtree(old, ignore_errors=True)
    accelerator.wait_for_everyone()
    return final


def read_trainer_state(path: str | Path) -> dict[str, Any]:
    """``state/trainer.json`` of the checkpoint at ``path`` (step, data position, extra metadata)."""
    tj = Path(path) / "state" / "trainer.json"
    if not tj.is_file():
        raise CheckpointError(f"{path} is not a training checkpoint (no state/trainer.json)")
    try:
        return json.loads(tj.read_text())
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{tj} is not valid JSON: {e}") from e


def read_extra(path: str | Path) -> dict[str, Any]:
    """The ``extra`` metadata a checkpoint was saved with (the run's config, the log window, ...)."""
    extra = read_trainer_state(path).get("extra")
    return extra if isinstance(extra, dict) else {}


def load_checkpoint(path: str | Path, *, model: torch.nn.Module, ema: EMA, optimizer: torch.optim.Optimizer,
                    scheduler: Any, accelerator: Any,
                    generators: dict[str, torch.Generator] | None = None) -> ResumeState:
    """Restore everything :func:`save_checkpoint` wrote into the given live objects."""
    path = Path(path)
    state_dir = path / "state"
    tj = state_dir / "trainer.json"
    trainer = read_trainer_state(path)
    if trainer.get("format") != STATE_FORMAT:
        raise CheckpointError(f"{tj}: unsupported checkpoint format {trainer.get('format')!r}")
    if trainer["world_size"] != accelerator.num_processes:
        raise CheckpointError(
            f"{path} was written by {trainer['world_size']} process(es) but this run has "
            f"{accelerator.num_processes}; resume with the same number of processes")
    device = next(model.parameters()).device
    skip = reloaded_prefixes(model)
    for target, name in ((model, "model.safetensors"), (ema.model, "ema.safetensors")):
        try:
            missing, unexpected = target.load_state_dict(_load_tensors(state_dir / name), strict=False)
        except RuntimeError as e:  # size mismatches: the policy config was edited since the checkpoint
            first = next((line.strip() for line in str(e).splitlines() if "size mismatch" in line), str(e)[:200])
            raise CheckpointError(f"{path}/state/{name}: the weights do not fit the policy built from the "
                                  f"configuration ({first}); the architecture cannot change on resume") from e
        missing = [k for k in missing if not k.startswith(skip)] if skip else missing
        if missing or unexpected:
            raise CheckpointError(f"{path}/state/{name}: weights do not match the policy (missing {missing[:5]}, "
                                  f"unexpected {unexpected[:5]})")
    ema.num_updates = int(trainer["ema_updates"])
    opt_tensors = {k: v.to(device) if v.dim() else v for k, v in
                   _load_tensors(state_dir / "optimizer.safetensors").items()}
    try:
        optimizer.load_state_dict(_optimizer_from_flat(trainer["optimizer"], opt_tensors))
    except (ValueError, KeyError, RuntimeError) as e:
        raise CheckpointError(f"{path}: the optimizer state does not fit this stage's parameters ({e})") from e
    scheduler.load_state_dict({**scheduler.state_dict(), **trainer["scheduler"]})
    rank = accelerator.process_index
    rng_json = state_dir / f"rng_rank{rank}.json"
    if not rng_json.is_file():
        raise CheckpointError(f"{path} has no RNG state for process {rank}")
    restore_rng(json.loads(rng_json.read_text()), _load_tensors(state_dir / f"rng_rank{rank}.safetensors"),
                generators)
    return ResumeState(step=int(trainer["step"]), position=DataPosition.from_dict(trainer["position"]),
                       extra=trainer.get("extra", {}), path=path)
