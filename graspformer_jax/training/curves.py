"""PNG plots of a run's curves (via ``viz.plot_curves``; matplotlib
Agg, atomic writes)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from graspformer_jax.training.logging import TRAIN_TERMS, history, read_jsonl
from graspformer_jax.viz import plot_curves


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
