"""Where training metrics go: a CSV (always), TensorBoard and W&B (optional), a loss-curve PNG.

Only the main process writes. On resume, CSV rows and TensorBoard events past the resumed step are
dropped first, so the files describe exactly one history.
"""

from __future__ import annotations

import csv
import io
import math
import warnings
from pathlib import Path
from typing import Any

from robobert._optional import require_module
from robobert.files import atomic_write_text

CSV_NAME = "metrics.csv"
PNG_NAME = "loss_curve.png"


class MetricsLogger:
    """Log ``{name: float}`` per optimizer step to ``<folder>/metrics.csv`` (+ TensorBoard / W&B)."""

    def __init__(self, folder: str | Path, *, enabled: bool = True, tensorboard: bool = True,
                 wandb: bool = False, resume_step: int = 0, run_name: str = "robobert",
                 config: dict[str, Any] | None = None):
        self.folder = Path(folder)
        self.enabled = enabled
        self.path = self.folder / CSV_NAME
        self.rows: list[dict[str, Any]] = []
        self._tb = None
        self._wandb = None
        if not enabled:
            return
        self.folder.mkdir(parents=True, exist_ok=True)
        if self.path.is_file():
            with open(self.path, newline="") as f:
                self.rows = [r for r in csv.DictReader(f) if int(r["step"]) <= resume_step]
            self._rewrite()
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
                self._tb = SummaryWriter(str(self.folder / "tensorboard"), purge_step=resume_step + 1)
            except ImportError:
                warnings.warn("tensorboard is not installed (pip install 'robobert[tensorboard]'); "
                              "metrics go to the CSV only", stacklevel=2)
        if wandb:
            wb = require_module("wandb", "wandb", "logging to Weights & Biases")
            self._wandb = wb.init(project="robobert", name=run_name, config=config or {},
                                  dir=str(self.folder), resume="allow")

    def _fieldnames(self) -> list[str]:
        names: list[str] = ["step"]
        for r in self.rows:
            names += [k for k in r if k not in names]
        return names

    def _rewrite(self) -> None:
        text = io.StringIO(newline="")
        w = csv.DictWriter(text, fieldnames=self._fieldnames(), restval="")
        w.writeheader()
        w.writerows(self.rows)
        atomic_write_text(self.path, text.getvalue())

    def log(self, step: int, metrics: dict[str, float]) -> None:
        if not self.enabled:
            return
        row = {"step": step, **{k: float(v) for k, v in metrics.items()}}
        new_keys = any(k not in (self.rows[0] if self.rows else {}) for k in row)
        self.rows.append(row)
        if new_keys or not self.path.is_file():
            self._rewrite()
        else:
            with open(self.path, "a", newline="") as f:
                csv.DictWriter(f, fieldnames=self._fieldnames(), restval="").writerow(row)
        if self._tb is not None:
            for k, v in metrics.items():
                self._tb.add_scalar(k, float(v), step)
        if self._wandb is not None:
            self._wandb.log(dict(metrics), step=step)

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()
            self._tb = None
        if self._wandb is not None:
            self._wandb.finish()
            self._wandb = None


def read_metrics(path: str | Path) -> list[dict[str, float]]:
    """Rows of a metrics CSV with numbers parsed (empty cells left out)."""
    with open(path, newline="") as f:
        return [{k: float(v) for k, v in r.items() if v not in ("", None)} for r in csv.DictReader(f)]


def plot_loss_curve(csv_path: str | Path, png_path: str | Path, title: str = "training loss") -> Path | None:
    """Draw train loss (and validation metrics, if logged) against the step; None when nothing to plot."""
    rows = read_metrics(csv_path)
    train = [(r["step"], r["train/loss"]) for r in rows if "train/loss" in r and math.isfinite(r["train/loss"])]
    if not train:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(*zip(*train), label="train loss", lw=1.2)
    for key, label in (("val/diffusion_loss", "val diffusion loss"), ("val/action_mse", "val action MSE")):
        pts = [(r["step"], r[key]) for r in rows if key in r]
        if pts:
            ax.plot(*zip(*pts), "o-", label=label, ms=4)
    ax.set_xlabel("optimizer step")
    ax.set_ylabel("loss")
    ax.set_yscale("log")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    png_path = Path(png_path)
    fig.savefig(png_path, dpi=100)
    plt.close(fig)
    return png_path
