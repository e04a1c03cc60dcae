"""PNG plots of a run's curves (via ``viz.plot_curves``) and of a sweep's results (matplotlib
Agg, atomic writes)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from graspformer_jax.training.logging import TRAIN_TERMS, history, read_jsonl
from graspformer_jax.viz import plot_curves, save_figure


def run_history(metrics_path: str | Path) -> dict:
    """``{"train/loss": [(step, value)], ..., "val/accuracy": [...]}`` from a metrics.jsonl."""
    records = read_jsonl(metrics_path)
    train = history(records, "train", TRAIN_TERMS)
    val = history(records, "val", ("accuracy",))
    out = {f"train/{k}": train[k] for k in TRAIN_TERMS if k in train}
    out.update({f"val/{k}": v for k, v in val.items()})
    return out


def plot_run(metrics_path: str | Path, png_path: str | Path, *, title: str = "") -> Path:
    """Loss terms and validation accuracy against the step, one panel each."""
    return plot_curves(run_history(metrics_path), png_path, title=title)


def plot_sweep(labels: Sequence[str], final: Sequence[float | None], best: Sequence[float | None],
               png_path: str | Path, *, title: str = "") -> Path:
    """Grouped bars of final and best validation accuracy per sweep run (missing values: 0,
    hatched)."""
    import matplotlib  # imported here: pyplot is slow to import and selects a backend

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    n = len(labels)
    if n == 0:
        raise ValueError("plot_sweep: no runs to plot")
    x = np.arange(n)
    fig, ax = plt.subplots(figsize=(max(5.0, 1.0 + 0.9 * n), 4.0))
    for offset, values, name in ((-0.2, final, "final"), (0.2, best, "best")):
        heights = [0.0 if v is None else 100.0 * v for v in values]
        bars = ax.bar(x + offset, heights, width=0.4, label=f"{name} val accuracy")
        for bar, v in zip(bars, values, strict=True):
            if v is None:
                bar.set_hatch("//")
    ax.set_xticks(x, labels, rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("top-1 rectangle accuracy (%)")
    ax.set_ylim(0, 100)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return save_figure(fig, png_path)
