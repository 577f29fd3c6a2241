"""``robobert ablate``: the paper's Table 3 on the built-in play table.

Every variant trains the ``tiny`` preset on the same demonstrations (a quickstart folder's store, or
one collected here by the quickstart's first phases) with the same steps and seeds, and is evaluated on
the same chains of the unseen scene D. Variants:

- training method: ``two-stage`` (the paper's recipe) versus ``nl-directly`` (one stage on natural
  language with everything unfrozen, the same total number of steps);
- augmentation (two-stage): none, each augmentation alone, all four, all but affine translation.

Each (variant, seed) lives in ``OUT/<variant>/seed<k>/`` and resumes like the quickstart; the table
(``OUT/ablation.md``, ``OUT/ablation.json``) gives the average length, the first subtask's success
rate and the held-out sampled-action error at the end of training (the signal of short runs; every
variant validates on the same held-out episodes), their spread over seeds, and the paper's ABC->D
figures beside ours. ``--store`` reuses the
demonstrations of an earlier run (e.g. a quickstart's ``OUT/store``); evaluation then renders the
cameras at that store's image sizes.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path
from typing import Any

from robobert.config import ConfigError
from robobert.data import Store
from robobert.quickstart import config_from_args, evaluate_policy, prepare_store, train_policy

# name -> (recipe, enabled augmentations, paper ABC->D average length +- spread, paper table row)
AUGMENTATIONS = ("salt_pepper", "translate", "color_jitter", "mixup")
VARIANTS: dict[str, tuple[str, tuple[str, ...], str, str]] = {
    "two-stage": ("two-stage", ("salt_pepper", "color_jitter", "mixup"), "3.79 +- 0.03", "Two-stage"),
    "nl-directly": ("direct", ("salt_pepper", "color_jitter", "mixup"), "1.25 +- 0.04", "NL. directly"),
    "no-augmentation": ("two-stage", (), "3.00 +- 0.02", "No Augmentation"),
    "salt-pepper": ("two-stage", ("salt_pepper",), "3.22 +- 0.03", "Salt-and-Pepper"),
    "affine": ("two-stage", ("translate",), "2.75 +- 0.03", "Affine Transformation"),
    "color-jitter": ("two-stage", ("color_jitter",), "3.65 +- 0.02", "Color Jitter"),
    "mixup": ("two-stage", ("mixup",), "3.23 +- 0.04", "Robotic Mixup"),
    "all": ("two-stage", AUGMENTATIONS, "3.52 +- 0.02", "Combining All"),
    # "Combining All w/o Aff." is the two-stage row: the same configuration, trained once.
}


def augment_config(enabled: tuple[str, ...]):
    """An AugmentConfig (paper parameters) with exactly the ``enabled`` augmentations switched on."""
    from robobert.data import AugmentConfig  # light for `robobert --help`: loaded when the verb runs

    return AugmentConfig(**{name: name in enabled for name in AUGMENTATIONS})


def run_variant(base, name: str, seed: int, out: Path, store: Path, progress: bool = True) -> dict[str, Any]:
    """Train and evaluate one (variant, seed) under ``base``'s budget; returns its evaluation summary
    with ``val_action_mse``, the held-out sampled-action error at the end of its last stage."""
    recipe, enabled, _, _ = VARIANTS[name]
    folder = out / name / f"seed{seed}"
    cfg = base.replace(out=str(folder), seed=seed)
    policy, validation = train_policy(cfg, store, folder / "train", folder / "policy", recipe=recipe,
                                      augment=augment_config(enabled), progress=progress)
    if "val/action_mse" not in validation:
        raise ConfigError(f"{folder / 'train'}: the last stage has no final validation "
                          f"(got {sorted(validation)}); was it trained with validation data?")
    summary = dict(evaluate_policy(cfg, policy, folder / "eval", progress=progress))
    summary["val_action_mse"] = float(validation["val/action_mse"])
    return summary


def _spread(values: list[float], scale: float = 1.0, digits: int = 2) -> str:
    mean = statistics.fmean(values) * scale
    std = (statistics.pstdev(values) if len(values) > 1 else 0.0) * scale
    return f"{mean:.{digits}f} +- {std:.{digits}f}"


def summarize(out: Path, rows: dict[str, list[dict[str, float]]]) -> str:
    """Write ``ablation.json`` / ``ablation.md`` from per-variant lists of per-seed results
    (``{"avg_len": ..., "first_subtask": ..., "val_action_mse": ...}``, one per seed)."""
    lines = ["| variant | ours: avg. len. (mean +- std over seeds) | ours: 1st subtask success % "
             "| ours: held-out action MSE | seeds | paper (ABC->D) |", "|---|---:|---:|---:|---:|---:|"]
    for name, results in rows.items():
        label = VARIANTS[name][3] + (" = Combining All w/o Aff." if name == "two-stage" else "")
        avg = _spread([r["avg_len"] for r in results])
        first = _spread([r["first_subtask"] for r in results], 100.0, 1)
        mse = _spread([r["val_action_mse"] for r in results], digits=3)
        lines.append(f"| {label} | {avg} | {first} | {mse} | {len(results)} | {VARIANTS[name][2]} |")
    text = "\n".join(lines) + "\n"
    (out / "ablation.md").write_text(text)
    (out / "ablation.json").write_text(json.dumps(rows, indent=2) + "\n")
    return text


def store_camera_sizes(store: Path) -> tuple[int, int]:
    """(static, gripper) image sizes of a store's cameras (square images, as the play table records)."""
    from robobert.policy.demonstrations import record_of_store  # light for `robobert --help`

    record = record_of_store(Store(store))
    sizes = []
    for cam in ("rgb_static", "rgb_gripper"):
        size = record.size_of(cam)
        if size is None:
            raise ConfigError(f"{store}: has no {cam} images (has {sorted(record.camera_sizes)})")
        if size[0] != size[1]:
            raise ConfigError(f"{store}: {cam} images are {size[0]}x{size[1]}; the play table renders square images")
        sizes.append(size[0])
    return sizes[0], sizes[1]


def run_ablation(base, variants: list[str], seeds: list[int], out: Path, progress: bool = True,
                 store: Path | None = None) -> str:
    """Collect and convert once (the quickstart's first phases) unless ``store`` is given, then every
    variant and seed; a finished (variant, seed) is read back, not redone."""
    out.mkdir(parents=True, exist_ok=True)
    if store is None:
        store = prepare_store(base.replace(out=str(out / "data")), progress=progress)
    static, gripper = store_camera_sizes(store)
    base = base.replace(static_size=static, gripper_size=gripper)
    rows: dict[str, list[dict[str, float]]] = {name: [] for name in variants}
    for seed in seeds:  # seed-major: a partial ablation (stopped, out of time) already covers every variant
        for name in variants:
            print(f"== {name}, seed {seed}")
            summary = run_variant(base, name, seed, out, store, progress=progress)
            rows[name].append({"avg_len": float(summary["avg_len"]),
                               "first_subtask": float(summary["success_rates"][0]),
                               "val_action_mse": summary["val_action_mse"]})
            summarize(out, {k: v for k, v in rows.items() if v})
    return summarize(out, rows)


def register(subparsers) -> None:
    p = subparsers.add_parser("ablate", help="the paper's ablations (training method, augmentations) on the play table",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="runs/ablation")
    p.add_argument("--budget", type=float, default=40.0, metavar="MINUTES",
                   help="budget of ONE variant and seed, as for quickstart (default 40)")
    p.add_argument("--variants", default=",".join(VARIANTS), help=f"comma-separated, from {', '.join(VARIANTS)}")
    p.add_argument("--seeds", default="0,1,2", help="comma-separated training seeds (default 0,1,2)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--store", default=None, help="reuse this converted store (e.g. a quickstart's OUT/store) "
                                                 "instead of collecting demonstrations")
    for name in ("episodes-per-task", "steps-stage1", "steps-stage2", "chains", "max-steps", "batch-size"):
        p.add_argument(f"--{name}", type=int, default=None, help="override the budget's plan")
    p.add_argument("--tasks", default=None)
    p.add_argument("--speed", type=float, default=None, metavar="FACTOR",
                   help="this machine's training step time over the reference machine's (default: measured)")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_cli)


def _cli(args: argparse.Namespace) -> int:
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        print(f"error: unknown variant(s) {unknown}; known: {', '.join(VARIANTS)}", file=sys.stderr)
        return 2
    try:
        seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
        base = config_from_args(args)  # its out is replaced per variant and seed
        store = Path(args.store) if args.store else None
        if store is not None and not store.is_dir():
            raise FileNotFoundError(f"--store {store}: no such folder")
        print(run_ablation(base, variants, seeds, Path(args.out), progress=not args.quiet, store=store))
    except (ConfigError, ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0
