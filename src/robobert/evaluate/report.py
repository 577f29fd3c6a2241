"""Long-horizon metrics and their reports: ``results.json``, a Markdown table, two bar charts.

For chains of length 5: success rate at chain length k (k = 1..5) is the fraction of chains with at
least k consecutive successes; the average length is the mean number of consecutive successes
(0..5). Per task: how often it was attempted and how often it succeeded.

Both charts are functions of the summary alone (``plot_success``: by chain length,
``plot_per_task``: by task, grouped by category), so results merged from several runs are drawn the
same way.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping

from robobert.evaluate.rollout import ChainResult
from robobert.files import atomic_write_json
from robobert.task_model import CALVIN_TASK_ORDER, calvin_task_category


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


@dataclass(frozen=True)
class TaskBar:
    """One bar of the per-task chart: a task, its category, and its counts (``rate`` = successes / attempts)."""

    category: str
    task: str
    successes: int
    attempts: int

    @property
    def rate(self) -> float:
        return self.successes / self.attempts if self.attempts else 0.0


OTHER_CATEGORY = "other"
# CALVIN's 11 task categories (robobert.task_model.calvin_task_category), as the chart names them
CATEGORY_NAMES = {1: "rotate / push", 2: "slider", 3: "drawer", 4: "lift from table", 5: "lift from slider",
                  6: "lift from drawer", 7: "place", 8: "lights", 9: "push into drawer", 10: "stack", 11: "unstack"}


def task_group(task: str) -> str:
    """The category a task's bar is grouped under: CALVIN's (:data:`CATEGORY_NAMES`) for CALVIN's tasks,
    "other" for any other benchmark's."""
    return CATEGORY_NAMES[calvin_task_category(task)] if task in CALVIN_TASK_ORDER else OTHER_CATEGORY


def per_task_bars(summary: Mapping[str, Any]) -> list[TaskBar]:
    """The bars of :func:`plot_per_task`, in drawing order: CALVIN's categories in their order (then
    "other"), tasks within a category in CALVIN's task order (then by name). Only attempted tasks."""
    groups = {c: i for i, c in enumerate((*CATEGORY_NAMES.values(), OTHER_CATEGORY))}
    order = {t: i for i, t in enumerate(CALVIN_TASK_ORDER)}
    bars = [TaskBar(task_group(task), task, int(e["successes"]), int(e["attempts"]))
            for task, e in summary["per_task"].items() if int(e["attempts"]) > 0]
    return sorted(bars, key=lambda b: (groups[b.category], order.get(b.task, len(order)), b.task))


def per_task_figure(summary: Mapping[str, Any], title: str = ""):
    """The per-task chart as a matplotlib figure, and its bars (:func:`per_task_bars`).

    One row per attempted task, under a heading row per category: a grey bar (its attempts, 100%), the
    coloured part its successes, labelled ``successes/attempts``. The caller closes the figure.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    bars = per_task_bars(summary)
    rows: list[TaskBar | str] = []  # category headings and bars, top to bottom
    for bar in bars:
        last = rows[-1] if rows else None
        if not isinstance(last, TaskBar) or last.category != bar.category:
            rows.append(bar.category)
        rows.append(bar)
    fig, ax = plt.subplots(figsize=(6.4, 0.9 + 0.2 * max(1, len(rows))), dpi=110)
    palette = plt.get_cmap("tab10")
    cats = list(dict.fromkeys(b.category for b in bars))
    labels = []
    for y, row in enumerate(reversed(rows)):
        if isinstance(row, str):
            labels.append(row.upper())
            continue
        labels.append(row.task)
        ax.barh(y, 100, color="#e4e4e4", height=0.72)
        ax.barh(y, 100 * row.rate, color=palette(cats.index(row.category) % 10), height=0.72)
        ax.text(101.5, y, f"{row.successes}/{row.attempts}", va="center", fontsize=7)
    ax.set_yticks(range(len(labels)), labels, fontsize=7)
    for tick, row in zip(ax.get_yticklabels(), reversed(rows)):
        if isinstance(row, str):
            tick.set_fontweight("bold")
    ax.set_xlim(0, 112)
    ax.set_ylim(-0.6, len(labels) - 0.4)
    ax.set_xticks([0, 25, 50, 75, 100])
    ax.set_xlabel("successes / attempts (%)", fontsize=8)
    ax.tick_params(axis="x", labelsize=7)
    for side in ("top", "right"):
        ax.spines[side].set_visible(False)
    head = f"{title}: " if title else ""
    attempts = sum(b.attempts for b in bars)
    ax.set_title(f"{head}success by task ({attempts} subtasks attempted in {summary['num_chains']} chains)",
                 fontsize=8)
    fig.tight_layout()
    return fig, bars


def plot_per_task(summary: Mapping[str, Any], path: str | Path, title: str = "") -> list[TaskBar]:
    """Write :func:`per_task_figure` to ``path`` (PNG); returns the bars drawn."""
    import matplotlib.pyplot as plt

    fig, bars = per_task_figure(summary, title)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return bars


def write_report(
    folder: str | Path, results: Iterable[ChainResult], meta: Mapping[str, Any] | None = None, title: str = ""
) -> dict[str, Any]:
    """Write ``results.json`` (summary, meta, every chain), ``results.md``, ``success_by_length.png`` and
    ``success_by_task.png``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    results = sorted(results, key=lambda r: r.index)
    summary = summarize(results)
    doc = {"summary": summary, "meta": dict(meta or {}), "chains": [r.to_dict() for r in results]}
    atomic_write_json(folder / "results.json", doc, indent=1)
    (folder / "results.md").write_text(markdown_table(summary, title))
    plot_success(summary, folder / "success_by_length.png", title)
    plot_per_task(summary, folder / "success_by_task.png", title)
    return summary
