"""What the diagnostics in this folder share: a finished run folder's config, datasets and policy."""

from __future__ import annotations

from pathlib import Path


def load_run(run: Path, language: str, threads: int):
    """``run`` holds ``run_config.json`` (a ``robobert train`` folder) or ``train/run_config.json`` (a
    quickstart) and ``policy/`` -> (RunConfig, train dataset, held-out dataset, policy in eval mode).
    Exits with a message naming what is missing, or when the run holds out no episodes."""
    import torch

    from robobert.data import build_datasets
    from robobert.policy import RoboBERTPolicy
    from robobert.train.config import RunConfig
    from robobert.files import finished_run

    found = finished_run(run)
    if found is None:
        raise SystemExit(f"{run}: needs run_config.json (or train/run_config.json) and policy/; "
                         f"pass a finished training or quickstart folder")
    torch.set_num_threads(threads)
    cfg = RunConfig.load(found[0])
    train, val = build_datasets(cfg.data, cfg.policy, language=language)
    if val is None:
        raise SystemExit(f"{cfg.data.path}: the run holds out no episodes (data.val_fraction = 0)")
    return cfg, train, val, RoboBERTPolicy.from_pretrained(found[1]).eval()
