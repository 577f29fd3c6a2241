"""What more training steps buy: a finished quickstart continued in cycles of stage-2 steps, each
cycle's policy evaluated in the quickstart's unseen scene.

Cycle i starts from cycle i-1's policy (cycle 1 from the quickstart's) and runs ``--steps`` optimizer
steps of stage 2 (natural language, everything unfrozen, a fresh warm-up and cosine schedule: the
same as ``robobert train --config RUN/train/run_config.json --recipe stage2 --init-from POLICY
--steps N``). Then the long-horizon protocol runs on the quickstart's chains of its evaluation scene.
Finished cycles and evaluated chains are kept, so an interrupted curve resumes. Prints a Markdown
table (total steps, held-out action error, average length, first-subtask rate, seconds per step) and
writes it with a plot of average length against steps:

    python experiments/steps_curve.py runs/quickstart --cycles 3 --steps 3000
    # -> runs/quickstart/steps_curve/{cycle_1,...}/{train,eval}, steps_curve.md, steps_curve.png

``--report`` only reads what is there (no training, no evaluation).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
from pathlib import Path


def machine() -> str:
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return f"{platform.system()} {platform.machine()}, {os.cpu_count()} CPUs, load average {load:.1f}"


def quickstart_point(run: Path, qcfg) -> dict | None:
    """The quickstart's own policy as the curve's first point (None before its evaluation finished)."""
    done = run / "train" / "stage2" / "DONE.json"
    results = run / "eval" / "results.json"
    if not (done.is_file() and results.is_file()):
        return None
    return point("quickstart", qcfg.steps_stage1 + qcfg.steps_stage2, done, results)


def point(name: str, total_steps: int, done: Path, results: Path) -> dict:
    info = json.loads(done.read_text())
    summary = json.loads(results.read_text())["summary"]
    return {"name": name, "steps": total_steps, "val_action_mse": info.get("validation", {}).get("val/action_mse"),
            "avg_len": summary["avg_len"], "first_subtask": summary["success_rates"][0],
            "chains": summary["num_chains"], "samples_per_s": info.get("samples_per_s"),
            "per_task": summary.get("per_task", {}), "results": results}


def cycle_config(base, folder: Path, init_from: Path, steps: int):
    """The quickstart's RunConfig turned into one continuation cycle: stage 2 only, ``steps`` steps."""
    stage = base.stage2
    stage = stage.replace(init_from=str(init_from), train=stage.train.replace(steps=steps, epochs=None))
    return base.replace(out=str(folder), recipe="stage2", stage2=stage)


def run_cycle(base, qcfg, folder: Path, init_from: Path, steps: int, chains: int, workers: int,
              progress: bool) -> None:
    """Train (or resume) and evaluate (or resume) one cycle; finished parts are not redone."""
    from robobert.quickstart import evaluate_policy
    from robobert.train.recipe import train

    train_dir, policy = folder / "train", folder / "train" / "policy"
    if not ((train_dir / "stage2" / "DONE.json").is_file() and policy.is_dir()):
        result = train(cycle_config(base, train_dir, init_from, steps), resume=(train_dir / "run_config.json").is_file(),
                       progress=progress)
        if not result.completed:
            raise SystemExit(f"{train_dir}: training stopped before the end; run the script again to resume")
    results = folder / "eval" / "results.json"
    if not (results.is_file() and json.loads(results.read_text())["summary"]["num_chains"] >= chains):
        evaluate_policy(qcfg.replace(chains=chains, workers=workers, video_chains=0), policy, folder / "eval",
                        progress=progress)


def table(rows: list[dict], steps_per_cycle: int, batch_size: int) -> str:
    lines = [f"| policy | total steps | held-out action MSE | chains | 1st subtask | Avg. Len. | s/step (batch {batch_size}) |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        mse = "-" if r["val_action_mse"] is None else f"{r['val_action_mse']:.3f}"
        rate = r.get("samples_per_s")
        step_s = "-" if not rate or rate != rate else f"{batch_size / rate:.2f}"
        lines.append(f"| {r['name']} | {r['steps']} | {mse} | {r['chains']} | {r['first_subtask']:.1%} | "
                     f"{r['avg_len']:.2f} | {step_s} |")
    return "\n".join(lines) + f"\n\nEach cycle: {steps_per_cycle} stage-2 steps from the row above's policy.\n"


def length_cap(chains: list, never: set[str]) -> float:
    """Average length a policy would reach on ``chains`` (task sequences) if every task in ``never``
    failed and every other succeeded: each chain ends at its first task from ``never``."""
    total = 0
    for tasks in chains:
        total += next((i for i, t in enumerate(tasks) if t in never), len(tasks))
    return total / max(1, len(chains))


RARE_RATE, RARE_MIN_ATTEMPTS = 0.1, 5  # "rarely solved": under 1 in 10 of at least 5 attempts


def task_totals(rows: list[dict]) -> dict[str, tuple[int, int]]:
    """Every attempted task -> (successes, attempts) summed over all the curve's policies, sorted by name."""
    tasks = sorted({t for r in rows for t in r["per_task"]})
    return {t: (sum(r["per_task"].get(t, {}).get("successes", 0) for r in rows),
                sum(r["per_task"].get(t, {}).get("attempts", 0) for r in rows)) for t in tasks}


def rarely_solved(rows: list[dict], rate: float = RARE_RATE, min_attempts: int = RARE_MIN_ATTEMPTS
                  ) -> dict[str, tuple[int, int]]:
    """Tasks that all the curve's policies together solved in fewer than ``rate`` of at least
    ``min_attempts`` attempts: task -> (successes, attempts)."""
    return {t: (won, tried) for t, (won, tried) in task_totals(rows).items()
            if tried >= min_attempts and won < rate * tried}


def cap_line(rows: list[dict], evaluated: list) -> str:
    """What the rarely solved tasks cost on their own: the bound on the protocol's 1000 play-table chains
    and on the chains evaluated here."""
    from robobert.evaluate.envs import playtable_protocol
    from robobert.evaluate.sequences import NUM_CHAINS, first_chains

    rare = rarely_solved(rows)
    rule = f"in fewer than {RARE_RATE:.0%} of at least {RARE_MIN_ATTEMPTS} attempts"
    if not rare:
        return f"No task was solved {rule}.\n"
    protocol = [c.tasks for c in first_chains(NUM_CHAINS, NUM_CHAINS, playtable_protocol())]
    listed = ", ".join(f"{t} {w}/{n}" for t, (w, n) in rare.items())
    return (f"Solved {rule}, over all these policies: {listed}. If they "
            f"always failed and every other task always succeeded, the average length would be "
            f"{length_cap(protocol, set(rare)):.2f} over the protocol's {NUM_CHAINS} chains "
            f"({length_cap(evaluated, set(rare)):.2f} over the {len(evaluated)} evaluated here).\n")


def task_table(rows: list[dict]) -> str:
    """Successes / attempts of every task (anywhere in a chain) for each policy of the curve, and over all."""
    lines = ["| task | " + " | ".join(r["name"] for r in rows) + " | all |",
             "|---|" + "---:|" * (len(rows) + 1)]
    for t, (won, tried) in task_totals(rows).items():
        cells = [r["per_task"].get(t, {"successes": 0, "attempts": 0}) for r in rows]
        lines.append(f"| {t} | " + " | ".join(f"{c['successes']}/{c['attempts']}" for c in cells)
                     + f" | {won}/{tried} |")
    return "\n".join(lines) + "\n\n"


def plot(rows: list[dict], path: Path, batch_size: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.5))
    steps = [r["steps"] for r in rows]
    ax.plot(steps, [r["avg_len"] for r in rows], "o-", label="average length (of 5)")
    ax.plot(steps, [r["first_subtask"] for r in rows], "s--", label="first subtask (share)")
    ax.set_xlabel(f"optimizer steps in total (batch {batch_size})")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title("unseen scene: more steps, same demonstrations", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run", type=Path, help="a finished `robobert quickstart` folder")
    p.add_argument("--cycles", type=int, default=3)
    p.add_argument("--steps", type=int, default=3000, help="stage-2 steps per cycle")
    p.add_argument("--chains", type=int, default=None, help="chains per evaluation (default: the quickstart's)")
    p.add_argument("--workers", type=int, default=None, help="evaluation workers (default: the quickstart's)")
    p.add_argument("--threads", type=int, default=0, help="torch threads for training (0: torch's default)")
    p.add_argument("--out", type=Path, default=None, help="default: RUN/steps_curve")
    p.add_argument("--report", action="store_true", help="only read finished cycles")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if args.cycles < 1 or args.steps < 1:
        p.error("--cycles and --steps must be >= 1")
    import torch

    from robobert.quickstart import QUICKSTART_CONFIG, QuickstartConfig
    from robobert.train.config import RunConfig

    if args.threads:
        torch.set_num_threads(args.threads)
    run = args.run
    qpath, rpath = run / QUICKSTART_CONFIG, run / "train" / "run_config.json"
    if not (qpath.is_file() and rpath.is_file() and (run / "policy" / "config.json").is_file()):
        raise SystemExit(f"{run}: not a finished quickstart (needs {QUICKSTART_CONFIG}, train/run_config.json "
                         f"and policy/); run `robobert quickstart --out {run}` first")
    qcfg, base = QuickstartConfig.load(qpath), RunConfig.load(rpath)
    chains, workers = args.chains or qcfg.chains, args.workers or qcfg.workers
    out = args.out or run / "steps_curve"
    first = quickstart_point(run, qcfg)
    rows = [first] if first else []
    previous, total = run / "policy", qcfg.steps_stage1 + qcfg.steps_stage2
    for i in range(1, args.cycles + 1):
        folder = out / f"cycle_{i}"
        total += args.steps
        if not args.report:
            print(f"cycle {i}/{args.cycles}: {args.steps} stage-2 steps from {previous}, then {chains} chains in "
                  f"scene {qcfg.eval_scene}", flush=True)
            run_cycle(base, qcfg, folder, previous, args.steps, chains, workers, not args.no_progress)
        done, results = folder / "train" / "stage2" / "DONE.json", folder / "eval" / "results.json"
        if not (done.is_file() and results.is_file()):
            break
        rows.append(point(f"cycle {i}", total, done, results))
        previous = folder / "train" / "policy"
    if not rows:
        raise SystemExit(f"{out}: nothing finished to report yet")
    out.mkdir(parents=True, exist_ok=True)
    evaluated = [c["tasks"] for c in json.loads(rows[-1]["results"].read_text())["chains"]]
    text = table(rows, args.steps, qcfg.batch_size) + "\n" + task_table(rows) + cap_line(rows, evaluated)
    (out / "steps_curve.md").write_text(text)
    plot(rows, out / "steps_curve.png", qcfg.batch_size)
    print(machine())
    print(text)
    print(f"table: {out / 'steps_curve.md'}  plot: {out / 'steps_curve.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
