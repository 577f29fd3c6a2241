"""Long-horizon metrics and their reports: ``results.json``, a Markdown table, a bar chart.

For chains of length 5: success rate at chain length k (k = 1..5) is the fraction of chains with at
least k consecutive successes; the average length is the mean number of consecutive successes
(0..5). Per task: how often it was attempted and how often it succeeded.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Iterable, Mapping

from robobert.evaluate.rollout import ChainResult


def summarize(results: Iterable[ChainResult], chain_length: int = 5) -> dict[str, Any]:
    """Metrics of a set of chain results.

    Returns ``{"num_chains", "avg_len", "success_rates": [k=1..chain_length], "per_task":
    {task: {"attempts", "successes", "rate"}}}``.
    """
    results = list(results)
    n = len(results)
    if n == 0:
        raise ValueError("no chain results to summarize")
    lengths = [r.successes for r in results]
    rates = [sum(1 for s in lengths if s >= k) / n for k in range(1, chain_length + 1)]
    per_task: dict[str, dict[str, Any]] = {}
    for r in results:
        for sub in r.subtasks:
            entry = per_task.setdefault(sub.task, {"attempts": 0, "successes": 0})
            entry["attempts"] += 1
            entry["successes"] += int(sub.success)
    for entry in per_task.values():
        entry["rate"] = entry["successes"] / entry["attempts"]
    return {
        "num_chains": n,
        "avg_len": sum(lengths) / n,
        "success_rates": rates,
        "per_task": dict(sorted(per_task.items())),
    }


def markdown_table(summary: Mapping[str, Any], title: str = "") -> str:
    """The paper's table layout: success at chain length 1..5 and the average length, then per task."""
    rates = summary["success_rates"]
    lines = [f"### {title}", ""] if title else []
    lines += [
        "| chains | " + " | ".join(f"{k} task{'s' if k > 1 else ''}" for k in range(1, len(rates) + 1)) + " | Avg. Len. |",
        "|---:|" + "---:|" * len(rates) + "---:|",
        f"| {summary['num_chains']} | " + " | ".join(f"{100 * r:.1f}%" for r in rates) + f" | {summary['avg_len']:.2f} |",
        "",
        "| task | successes | attempts | rate |",
        "|---|---:|---:|---:|",
    ]
    for task, e in summary["per_task"].items():
        lines.append(f"| {task} | {e['successes']} | {e['attempts']} | {100 * e['rate']:.0f}% |")
    return "\n".join(lines) + "\n"


def plot_success(summary: Mapping[str, Any], path: str | Path, title: str = "") -> Path:
    """A bar chart (PNG) of the success rate at chain length 1..5, the average length in the title."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    rates = summary["success_rates"]
    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=120)
    ks = list(range(1, len(rates) + 1))
    bars = ax.bar(ks, [100 * r for r in rates], color="#3b6ea8")
    for bar, r in zip(bars, rates):
        ax.text(bar.get_x() + bar.get_width() / 2, 100 * r + 1.5, f"{100 * r:.0f}%", ha="center", fontsize=8)
    ax.set_xticks(ks)
    ax.set_xlabel("tasks completed in a row")
    ax.set_ylabel("chains (%)")
    ax.set_ylim(0, 110)
    head = f"{title}: " if title else ""
    ax.set_title(f"{head}avg. length {summary['avg_len']:.2f} over {summary['num_chains']} chains", fontsize=9)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def write_report(
    folder: str | Path, results: Iterable[ChainResult], meta: Mapping[str, Any] | None = None, title: str = ""
) -> dict[str, Any]:
    """Write ``results.json`` (summary, meta, every chain), ``results.md`` and ``success_by_length.png``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    results = sorted(results, key=lambda r: r.index)
    summary = summarize(results)
    doc = {"summary": summary, "meta": dict(meta or {}), "chains": [r.to_dict() for r in results]}
    tmp = folder / "results.json.tmp"
    tmp.write_text(json.dumps(doc, indent=1) + "\n")
    tmp.replace(folder / "results.json")
    (folder / "results.md").write_text(markdown_table(summary, title))
    plot_success(summary, folder / "success_by_length.png", title)
    return summary
