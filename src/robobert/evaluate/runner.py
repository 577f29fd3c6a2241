"""The evaluation run: the first N fixed chains over K worker processes, resumable, with a report.

Every finished chain is appended as one JSON line to ``OUT/chains.jsonl`` the moment it finishes;
a re-run with the same output folder reads it back and never re-runs a finished chain, so an
interrupted evaluation (Ctrl-C, a killed job) resumes where it stopped, and ``--chains`` can grow
from one run to the next. The settings that change results (environment, scene, step limit,
policy, seeds, camera sizes, device type, and a SHA-256 of the checkpoint's weights) form the resume key in
``OUT/eval_key.json``; finished chains are reused only under the same key. Each chain seeds
torch and NumPy with ``seed + chain index``, so its result does not depend on which worker ran it.
At the end ``results.json``, ``results.md`` and ``success_by_length.png`` are written for the
selected chains (``robobert.evaluate.report``); rollout videos of the first ``video_chains`` chains go to
``OUT/videos/``.

Over ranks (``shard``, see :mod:`robobert.ranks`) each rank evaluates every N-th chain and appends to
its own ``OUT/parts/rank-I-of-N.jsonl``; every rank reads all the parts, so no chain is run twice
even when the rank count changes between runs, and the rank that finds every selected chain done
writes the report (:func:`merge`), the same one a single process writes.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import os
import platform
import queue
import sys
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Literal

import numpy as np

from robobert.config import Config, ConfigError, require, require_image_size
from robobert.evaluate import policies
from robobert.evaluate.calvin import build_calvin_env, calvin_chains, check_setup, split_name
from robobert.evaluate.chain_store import (  # noqa: F401  (PARTS_DIR, RESULTS_FILE, load_finished: re-exported)
    PARTS_DIR, RESULTS_FILE, already_merged, append_result, load_all_finished, load_finished, mark_merged,
    missing_hint, own_results_file, result_files)
from robobert.evaluate.defaults import FALLBACK_SIZES, checkpoint_camera_sizes
from robobert.evaluate.envs import EvalEnv, PlayTableEvalEnv, playtable_protocol
from robobert.evaluate.policies import EvalPolicy
from robobert.evaluate.report import write_report
from robobert.evaluate.rollout import EP_LEN, ChainResult, run_chain
from robobert.evaluate.sequences import NUM_CHAINS, EvalChain, first_chains
from robobert.evaluate.video import VideoRecorder
from robobert.files import atomic_write_json
from robobert.ranks import Shard, folder_lock, rank_device

CONFIG_FILE = "eval_config.json"
KEY_FILE = "eval_key.json"
# settings that change what a chain's result means; the others (chains, workers, video_chains, threads) may change
# on resume. The resume key adds the device type and a SHA-256 of the checkpoint's weights and config.
RESULT_KEYS = ("env", "scene", "max_steps", "total_chains", "seed", "policy", "checkpoint", "calvin_dataset",
               "static_size", "gripper_size")


@dataclass
class EvalConfig(Config):
    """Settings of one long-horizon evaluation.

    env: "playtable" (built-in PyBullet table) or "calvin" (the real calvin_env, installed separately).
    scene: play-table scene "A".."D" (CALVIN evaluates on the unseen "D").
    chains: how many chains of the fixed list to evaluate (its first ``chains``).
    total_chains: size of the fixed list (CALVIN: 1000, split evenly over the 192 initial states).
    workers: parallel worker processes (each builds its own environment and policy).
    max_steps: step limit per subtask (CALVIN's EP_LEN, 360).
    video_chains: record rollout videos of the first ``video_chains`` chains; video_format "gif" or "mp4";
    video_size: (height, width) of the play table's render-only view in the videos (the policy's
    cameras are shown beside it at their native sizes, scaled up).
    policy: "checkpoint" (a trained RoboBERT folder), "expert" (play table's scripted experts), "noop".
    seed: base seed; chain i samples its diffusion noise from ``seed + i``.
    torch_threads: intra-op threads per worker process.
    backend: inference backend of a checkpoint policy: "auto" (the fastest available, see
    :mod:`robobert.policy.backend`), "torch" or "onnxruntime"; graphs are kept in ``CHECKPOINT/onnx``.
    static_size, gripper_size: camera sizes (height, width) the policy was trained on: the play
    table renders at them; with ``env="calvin"`` they are checked against the split's cameras. None:
    the checkpoint's record of them (``demonstrations.json``), else CALVIN's 200x200 and 84x84
    (``robobert.evaluate.defaults``); :func:`evaluate` fills them in before anything runs.
    """

    LEGACY_FIELDS = {"video": "video_chains"}  # saved before video_chains had its name

    env: Literal["playtable", "calvin"] = "playtable"
    scene: str = "D"
    chains: int = NUM_CHAINS
    total_chains: int = NUM_CHAINS
    workers: int = 1
    max_steps: int = EP_LEN
    video_chains: int = 0
    video_format: Literal["gif", "mp4"] = "gif"
    video_size: tuple[int, int] = (360, 480)
    policy: Literal["checkpoint", "expert", "noop"] = "checkpoint"
    checkpoint: str | None = None
    calvin_dataset: str | None = None
    seed: int = 0
    device: str = "cpu"
    torch_threads: int = 1
    backend: Literal["auto", "torch", "onnxruntime"] = "auto"
    static_size: tuple[int, int] | None = None
    gripper_size: tuple[int, int] | None = None

    def validate(self) -> None:
        require(self.total_chains >= 1, f"total_chains must be positive, got {self.total_chains}")
        require(1 <= self.chains <= self.total_chains, f"chains must be in 1..{self.total_chains}, got {self.chains}")
        require(self.workers >= 1, f"workers must be at least 1, got {self.workers}")
        require(self.max_steps >= 1, f"max_steps must be positive, got {self.max_steps}")
        require(self.video_chains >= 0, f"video_chains must be >= 0, got {self.video_chains}")
        require_image_size("video_size", self.video_size)
        require(self.torch_threads >= 1, f"torch_threads must be >= 1, got {self.torch_threads}")
        for name in ("static_size", "gripper_size"):
            if getattr(self, name) is not None:
                require_image_size(name, getattr(self, name))
        if self.env == "playtable":
            require(self.scene in ("A", "B", "C", "D"), f"play-table scene must be one of A, B, C, D; got {self.scene!r}")
        if self.policy == "checkpoint":
            require(bool(self.checkpoint), "policy 'checkpoint' needs the checkpoint folder")
        if self.policy == "expert":
            require(self.env == "playtable", "the scripted experts exist only for the built-in play table")
        if self.env == "calvin":
            require(bool(self.calvin_dataset), "--env calvin needs --calvin-dataset (a CALVIN split folder)")


EnvFactory = Callable[[EvalConfig], EvalEnv]
PolicyFactory = Callable[[EvalConfig, EvalEnv], EvalPolicy]


def build_env(cfg: EvalConfig) -> EvalEnv:
    """The environment ``cfg.env`` names."""
    if cfg.env == "playtable":
        return PlayTableEvalEnv(scene=cfg.scene, seed=cfg.seed,
                                static_size=tuple(cfg.static_size or FALLBACK_SIZES["static_size"]),
                                gripper_size=tuple(cfg.gripper_size or FALLBACK_SIZES["gripper_size"]),
                                view_size=tuple(cfg.video_size))
    return build_calvin_env(cfg)


def build_policy(cfg: EvalConfig, env: EvalEnv) -> EvalPolicy:
    """The policy ``cfg.policy`` names, for the environment ``env``."""
    if cfg.policy == "noop":
        return policies.NoopPolicy()
    if cfg.policy == "expert":
        return policies.ExpertPolicy.for_env(env)
    return policies.CheckpointPolicy.from_pretrained(cfg.checkpoint or "", device=cfg.device, backend=cfg.backend)


def chains_for(cfg: EvalConfig) -> list[EvalChain]:
    """The chains the run evaluates: the first ``cfg.chains`` of the fixed list (CALVIN's own with ``--env calvin``
    when calvin_models is installed)."""
    if cfg.env == "calvin":
        return calvin_chains(cfg.total_chains)[: cfg.chains]

    return first_chains(cfg.chains, cfg.total_chains, playtable_protocol())


def checkpoint_digest(folder: str | Path | None) -> str | None:
    """SHA-256 over a policy folder's ``config.json`` and ``model.safetensors`` (None: no such files)."""
    if not folder:
        return None
    digest = hashlib.sha256()
    for name in ("config.json", "model.safetensors"):
        path = Path(folder) / name
        if not path.is_file():
            return None
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 22), b""):
                digest.update(block)
    return digest.hexdigest()


def result_key(cfg: EvalConfig) -> dict[str, Any]:
    """Everything that changes a chain's result: the settings of :data:`RESULT_KEYS`, the device type
    (CPU and CUDA draw different noise) and, for a checkpoint, the digest of its weights and config."""
    data = cfg.to_dict()
    key = {k: data[k] for k in RESULT_KEYS}
    key["device_type"] = str(cfg.device).split(":")[0]
    key["weights_sha256"] = checkpoint_digest(cfg.checkpoint) if cfg.policy == "checkpoint" else None
    return key


def _check_resume(out: Path, cfg: EvalConfig) -> None:
    key = result_key(cfg)
    key_path = out / KEY_FILE
    if any(f.stat().st_size > 0 for f in result_files(out)):
        if not key_path.is_file():
            raise ConfigError(f"{out} holds chain results without a resume key (written by an earlier version): "
                              "their weights and settings cannot be checked; use another output folder, or delete "
                              f"{out / RESULTS_FILE} to evaluate anew")
        old = json.loads(key_path.read_text())
        diff = {k: (old.get(k), v) for k, v in key.items() if old.get(k) != v}
        if diff:
            named = {k: ("<other weights>", "<these weights>") if k == "weights_sha256" else v for k, v in diff.items()}
            raise ConfigError(
                f"{out} holds an evaluation with other settings {named} (stored, now); "
                "use another output folder or the same settings to resume"
            )
    atomic_write_json(key_path, key)
    atomic_write_json(out / CONFIG_FILE, cfg.to_dict())


def with_camera_sizes(cfg: EvalConfig, log: Callable[[str], None] | None = None) -> EvalConfig:
    """``cfg`` with its play-table camera sizes filled in from the checkpoint's demonstrations (see
    :mod:`robobert.evaluate.defaults`); notes and mismatch warnings go to ``log`` (default: stderr)."""
    if cfg.env != "playtable":
        return cfg

    log = log or _stderr
    given = {"static_size": cfg.static_size, "gripper_size": cfg.gripper_size}
    resolved = checkpoint_camera_sizes(cfg.checkpoint if cfg.policy == "checkpoint" else None, given)
    for note in resolved.notes:
        log(f"note: {note}")
    for warning in resolved.warnings:
        log(f"warning: {warning}")
    return cfg.replace(**resolved.sizes)


def _stderr(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def _seed_everything(seed: int) -> None:
    np.random.seed(seed % (2**32))
    try:
        import torch

        torch.manual_seed(seed)
    except ImportError:  # pragma: no cover - torch is a core dependency
        pass


def evaluate_one(env: EvalEnv, policy: EvalPolicy, chain: EvalChain, cfg: EvalConfig, out: Path) -> ChainResult:
    """One chain with the run's seeding and, for the first ``cfg.video_chains`` chains, a rollout video."""
    _seed_everything(cfg.seed + chain.index)
    recorder = None
    if chain.index < cfg.video_chains:
        recorder = VideoRecorder(out / "videos" / f"chain_{chain.index:04d}.{cfg.video_format}",
                                 max_steps=cfg.max_steps)
    try:
        result = run_chain(env, policy, chain, cfg.max_steps, frame_sink=recorder)
    finally:
        if recorder is not None:
            recorder.close()
    return result


def _worker_main(cfg_dict, env_factory, policy_factory, out, tasks, results) -> None:  # pragma: no cover - subprocess
    cfg = EvalConfig.from_dict(cfg_dict)
    try:
        import torch

        torch.set_num_threads(cfg.torch_threads)
        env = env_factory(cfg)
        policy = policy_factory(cfg, env)
        while True:
            item = tasks.get()
            if item is None:
                break
            chain = EvalChain.from_dict(item)
            results.put(("ok", evaluate_one(env, policy, chain, cfg, Path(out)).to_dict()))
        env.close()
    except KeyboardInterrupt:
        pass
    except ValueError as e:  # a mismatch of settings or observations: its message says it all
        results.put(("invalid", f"{e}"))
    except BaseException:
        results.put(("error", traceback.format_exc()))


def _progress(total: int, initial: int, show: bool):
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, desc="chains", unit="chain", disable=not show, dynamic_ncols=True)


def _postfix(bar, results: dict[int, ChainResult]) -> None:
    if results:
        lengths = [r.successes for r in results.values()]
        bar.set_postfix_str(f"avg len {sum(lengths) / len(lengths):.2f}")


def evaluate(
    cfg: EvalConfig,
    out_dir: str | Path,
    env_factory: EnvFactory = build_env,
    policy_factory: PolicyFactory = build_policy,
    chains: list[EvalChain] | None = None,
    progress: bool = True,
    shard: Shard = Shard(),
    log: Callable[[str], None] | None = None,
) -> dict[str, Any] | None:
    """Run (or resume) an evaluation and write its report; returns the summary.

    Args:
        cfg: the run's settings.
        out_dir: output folder (also the resume store).
        env_factory, policy_factory: build an environment / policy inside each worker; with
            ``cfg.workers > 1`` they must be picklable (module-level functions).
        chains: override the chains to evaluate (default: the first ``cfg.chains`` of the fixed list).
        shard: evaluate only this rank's share (:meth:`Shard.take`) into ``OUT/parts/``; the rank that
            completes the set writes the report, the others return None.
        log: where the notes on the camera sizes picked and the warnings on a mismatch with the
            checkpoint's demonstrations go (default: stderr).
    """
    if cfg.policy == "checkpoint" and policy_factory is build_policy:
        ckpt = Path(cfg.checkpoint or "")
        if not (ckpt / "config.json").is_file() or not (ckpt / "model.safetensors").is_file():
            raise FileNotFoundError(f"{ckpt} is not a policy folder (config.json + model.safetensors expected)")
    cfg = with_camera_sizes(cfg, log)
    if cfg.video_chains and cfg.env == "calvin":
        (log or _stderr)("note: calvin_env has no render-only camera: the videos show its static camera, scaled up")
    calvin_setup = None
    if cfg.env == "calvin" and env_factory is build_env:
        calvin_setup = check_setup(cfg)  # fail here, with the reason, rather than inside a worker
        if chains is not None:
            calvin_setup["chains"] = "given by the caller"
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    with folder_lock(out):  # ranks starting together write eval_config.json one at a time
        _check_resume(out, cfg)
    selected = chains if chains is not None else chains_for(cfg)
    store = own_results_file(out, shard)
    store.parent.mkdir(parents=True, exist_ok=True)
    mine = shard.take(selected)
    mine_ids = {c.index for c in mine}
    done = {i: r for i, r in load_all_finished(out, selected, own=store).items() if i in mine_ids}
    todo = [c for c in mine if c.index not in done]
    t0 = time.perf_counter()
    bar = _progress(len(mine), len(done), progress)
    _postfix(bar, done)
    run_cfg = cfg.replace(device=rank_device(cfg.device, shard))
    try:
        if todo and cfg.workers == 1:
            _run_inline(run_cfg, out, env_factory, policy_factory, todo, store, done, bar)
        elif todo:
            _run_workers(run_cfg, out, env_factory, policy_factory, todo, store, done, bar)
    finally:
        bar.close()
    if not shard.sharded:
        return report(cfg, out, done, selected, time.perf_counter() - t0, len(todo), calvin_setup)
    with folder_lock(out):  # the rank that finds every chain done merges (once, when two finish together)
        finished = load_all_finished(out, selected)
        if len(finished) < len(selected) or already_merged(out):
            return None
        summary = report(cfg, out, finished, selected, time.perf_counter() - t0, len(todo), calvin_setup)
        mark_merged(out)
        return summary


def report(cfg: EvalConfig, out: Path, done: dict[int, ChainResult], selected: list[EvalChain],
           wall_seconds: float, chains_run: int, calvin_setup: dict[str, Any] | None = None) -> dict[str, Any]:
    """Write ``results.json`` / ``results.md`` / the plots of the ``selected`` chains; the one report of
    a single process and of a merge of ranks. ``calvin_setup``: what ``--env calvin`` ran with
    (:func:`robobert.evaluate.calvin.check_setup`), kept as ``meta.calvin``."""
    meta = {
        "config": cfg.to_dict(),
        "protocol": {
            "chain_length": 5,
            "max_steps_per_subtask": cfg.max_steps,
            "policy_reset": "before every subtask",
            "chains": f"first {len(selected)} of {cfg.total_chains} fixed chains",
        },
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version()},
        "wall_seconds_this_run": round(wall_seconds, 2),
        "chains_run_this_run": chains_run,
    }
    if calvin_setup is not None:
        meta["calvin"] = calvin_setup
    return write_report(out, done.values(), meta, title=report_title(cfg))


def report_title(cfg: EvalConfig) -> str:
    """The results table's title: environment and scene (play table) or split (CALVIN), and the policy."""
    if cfg.env == "calvin":
        return f"calvin {split_name(cfg.calvin_dataset or '')} ({cfg.policy})"
    return f"{cfg.env} {cfg.scene} ({cfg.policy})"


def merge(out_dir: str | Path, chains: list[EvalChain] | None = None) -> dict[str, Any]:
    """The report of the evaluation in ``out_dir`` from all its ranks' parts (``robobert eval --merge``).

    Raises ValueError naming the missing chains, and the ranks to re-run, when a part is incomplete.
    """
    out = Path(out_dir)
    if not (out / CONFIG_FILE).is_file():
        raise FileNotFoundError(f"{out / CONFIG_FILE} not found: {out} is not an evaluation output folder")
    cfg = EvalConfig.load(out / CONFIG_FILE)
    selected = chains if chains is not None else chains_for(cfg)
    t0 = time.perf_counter()
    with folder_lock(out):
        done = load_all_finished(out, selected)
        missing = [(pos, c.index) for pos, c in enumerate(selected) if c.index not in done]
        if missing:
            raise ValueError(f"{out}: {len(missing)} of {len(selected)} chains not evaluated yet "
                             f"({missing_hint(out, missing)})")
        summary = report(cfg, out, done, selected, time.perf_counter() - t0, 0)
        mark_merged(out)
        return summary


def _run_inline(cfg, out, env_factory, policy_factory, todo, store, done, bar) -> None:
    env = env_factory(cfg)
    try:
        policy = policy_factory(cfg, env)
        for chain in todo:
            result = evaluate_one(env, policy, chain, cfg, out)
            append_result(store, result)
            done[result.index] = result
            bar.update(1)
            _postfix(bar, done)
    finally:
        env.close()


def _run_workers(cfg, out, env_factory, policy_factory, todo, store, done, bar) -> None:
    ctx = mp.get_context("spawn")
    tasks, results = ctx.Queue(), ctx.Queue()
    for chain in todo:
        tasks.put(chain.to_dict())
    n = min(cfg.workers, len(todo))
    for _ in range(n):
        tasks.put(None)
    procs = [
        ctx.Process(
            target=_worker_main,
            args=(cfg.to_dict(), env_factory, policy_factory, str(out), tasks, results),
            daemon=True,
        )
        for _ in range(n)
    ]
    for p in procs:
        p.start()
    remaining = len(todo)
    finished = False
    try:
        while remaining:
            try:
                kind, payload = results.get(timeout=1.0)
            except queue.Empty:
                if not any(p.is_alive() for p in procs):
                    raise RuntimeError(f"all evaluation workers exited with {remaining} chains left") from None
                continue
            if kind == "invalid":
                raise ConfigError(payload)
            if kind == "error":
                raise RuntimeError(f"an evaluation worker failed:\n{payload}")
            result = ChainResult.from_dict(payload)
            append_result(store, result)
            done[result.index] = result
            remaining -= 1
            bar.update(1)
            _postfix(bar, done)
        finished = True
    finally:
        # every worker has its stop sentinel: after the last result let them close their env and exit on
        # their own (a terminated worker leaks its semaphores); on an error or Ctrl-C stop them at once
        for p in procs:
            p.join(timeout=30 if finished else 0)
        for p in procs:
            if p.is_alive():
                p.terminate()
        for p in procs:
            p.join(timeout=5)
        for q in (tasks, results):
            q.cancel_join_thread()
            q.close()
