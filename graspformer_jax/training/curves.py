"""PNG plots of a run's curves (via ``viz.plot_curves``) and of a sweep's results (matplotlib
Agg, atomic writes)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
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


def drop_idle_terms(history: dict, weights: Mapping[str, float] | None = None
                    ) -> tuple[dict, list[str]]:
    """``history`` without the train terms that say nothing, and what was left out: a term
    weighted 0 (not trained, e.g. ``size`` at ``objective.size_weight=0``) or constant 0 (e.g.
    ``class`` on single-class data), as ``["size (weight 0)", "class (constant 0)"]``."""
    kept, dropped = {}, []
    for name, points in history.items():
        kind, _, term = name.partition("/")
        if kind == "train" and (weights or {}).get(term) == 0:
            dropped.append(f"{term} (weight 0)")
        elif kind == "train" and points and all(value == 0 for _, value in points):
            dropped.append(f"{term} (constant 0)")
        else:
            kept[name] = points
    return kept, dropped


def plot_run(metrics_path: str | Path, png_path: str | Path, *, title: str = "",
             weights: Mapping[str, float] | None = None) -> Path:
    """The weighted total loss, the unweighted terms and the validation accuracy against the
    step, one panel each; terms weighted or constant 0 (:func:`drop_idle_terms`) are named in
    the title instead of drawn."""
    shown, dropped = drop_idle_terms(run_history(metrics_path), weights)
    if dropped:
        title = f"{title}\nnot shown: {', '.join(dropped)}".strip()
    labelled = {_panel_title(name): points for name, points in shown.items()}
    return plot_curves(labelled, png_path, title=title)


def _panel_title(name: str) -> str:
    """``train/loss`` is the weighted total, the other train terms are unweighted."""
    if name == "train/loss":
        return "train/loss (weighted total)"
    return f"{name} (unweighted)" if name.startswith("train/") else name


def plot_sweep(labels: Sequence[str], means: Sequence[float | None],
               stds: Sequence[float | None], png_path: str | Path, *, title: str = "",
               values: Sequence[Sequence[float]] | None = None,
               ylabel: str = "top-1 rectangle accuracy") -> Path:
    """One bar per sweep point: the mean accuracy with a +-std error bar and the replicates
    as dots. A point without a value is a hatched outline labelled "n/a"; a zero-accuracy bar
    is drawn as an outlined sliver labelled "0.0" so that it stays visible. Long labels and the
    title are wrapped, never clipped."""
    import textwrap

    import matplotlib  # imported here: pyplot is slow to import and selects a backend

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    n = len(labels)
    if n == 0:
        raise ValueError("plot_sweep: no runs to plot")
    x = np.arange(n)
    wrapped = ["\n".join(textwrap.wrap(label, 18)) or label for label in labels]
    lines = max(label.count("\n") + 1 for label in wrapped)
    fig, ax = plt.subplots(figsize=(max(6.0, 1.0 + 1.1 * n), 4.0 + 0.16 * lines))
    heights = [0.0 if m is None else 100.0 * m for m in means]
    errors = [0.0 if s is None else 100.0 * s for s in stds]
    bars = ax.bar(x, [max(h, 0.8) for h in heights], width=0.6, yerr=errors, capsize=4,
                  color="C0", edgecolor="black", linewidth=0.8, label="mean ± std")
    for bar, m, h, e in zip(bars, means, heights, errors, strict=True):
        if m is None:
            bar.set_facecolor("none")
            bar.set_hatch("//")
        ax.annotate("n/a" if m is None else f"{h:.1f}", (bar.get_x() + bar.get_width() / 2,
                    bar.get_height() + e), xytext=(0, 3), textcoords="offset points",
                    ha="center", va="bottom", fontsize=8)
    labelled = False
    for i, vs in enumerate(values or []):
        if vs:
            ax.plot(np.full(len(vs), x[i]) + np.linspace(-0.15, 0.15, len(vs)),
                    [100.0 * v for v in vs], "o", color="black", markersize=3,
                    label=None if labelled else "replicates")
            labelled = True
    ax.set_xticks(x, wrapped, fontsize=8)
    ax.set_ylabel("\n".join(textwrap.wrap(ylabel + " (%)", 40)), fontsize=9)
    ax.set_ylim(0, 122)
    ax.set_yticks(range(0, 101, 20))
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8, loc="upper right", ncol=2)
    if title:
        ax.set_title("\n".join(textwrap.wrap(title, 70)), fontsize=10)
    fig.tight_layout()
    return save_figure(fig, png_path)
