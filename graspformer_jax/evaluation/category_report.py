"""Per-category results of an evaluation: the AP table (console, JSON, Markdown), its bar
chart PNG, and mAPg's sensitivity to the decoding settings (grasps kept per image, a cap per
category, per-category or class-agnostic NMS)."""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from graspformer_jax.evaluation import decode, metrics
from graspformer_jax.fileio import atomic_write_text
from graspformer_jax.viz import save_figure

#: Grasps kept per image in the sensitivity table (after NMS, in rank order).
KEEP_VALUES = (1, 2, 3, 5, 10, 20, 50, 100)


def category_rows(mapg: dict, class_names: Sequence[str] | None) -> list[dict]:
    """``metrics.mapg`` output -> one row per ground-truth category, sorted by id:
    ``{"id", "name", "ap", "n_objects", "n_predictions", "n_true_positives"}``."""
    rows = []
    for c in sorted(mapg["per_category"], key=int):
        rec = mapg["per_category"][c]
        c = int(c)
        name = class_names[c] if class_names is not None and c < len(class_names) else f"class {c}"
        rows.append({"id": c, "name": str(name), "ap": float(rec["ap"]),
                     "n_objects": int(rec["n_positives"]),
                     "n_predictions": int(rec["n_predictions"]),
                     "n_true_positives": int(rec["n_true_positives"])})
    return rows


def format_category_table(rows: list[dict], mapg: float) -> str:
    """A fixed-width console table of :func:`category_rows`, mAPg last."""
    width = max([len(r["name"]) for r in rows] + [8])
    lines = [f"  {'category':<{width}}  {'AP %':>6}  {'objects':>7}  {'TP':>5}  {'predicted':>9}"]
    for r in rows:
        lines.append(f"  {r['name']:<{width}}  {100 * r['ap']:6.1f}  {r['n_objects']:7d}  "
                     f"{r['n_true_positives']:5d}  {r['n_predictions']:9d}")
    lines.append(f"  {'mAPg':<{width}}  {100 * mapg:6.1f}")
    return "\n".join(lines)


def category_markdown(rows: list[dict], mapg: float, *, title: str, notes: Sequence[str] = (),
                      sensitivity: list[dict] | None = None) -> str:
    """The per-category AP table (and the sensitivity table) as a Markdown document."""
    out = [f"# {title}", "", *[f"{n}  " for n in notes], "",
           "| category | AP (%) | objects | true positives | predictions |",
           "| --- | ---: | ---: | ---: | ---: |"]
    for r in rows:
        out.append(f"| {r['name']} | {100 * r['ap']:.1f} | {r['n_objects']} | "
                   f"{r['n_true_positives']} | {r['n_predictions']} |")
    out.append(f"| **mAPg** | **{100 * mapg:.1f}** | | | |")
    if sensitivity:
        out += ["", "## mAPg against the decoding settings", "", sensitivity_markdown(sensitivity)]
    return "\n".join(out) + "\n"


def plot_category_ap(rows: list[dict], mapg: float, path, *, title: str = "") -> Path:
    """Horizontal bars of AP per category (with the object count), a line at mAPg; PNG."""
    import matplotlib  # here, not at the top: pyplot takes 1-3 s to import and picks a backend

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    if not rows:
        raise ValueError("plot_category_ap: no categories to plot")
    names = [f"{r['name']} ({r['n_objects']})" for r in rows]
    aps = [100 * r["ap"] for r in rows]
    fig, ax = plt.subplots(figsize=(7.5, 1.2 + 0.42 * len(rows)))
    y = np.arange(len(rows))[::-1]
    bars = ax.barh(y, aps, color="#3b7dd8", height=0.65)
    for bar, v in zip(bars, aps, strict=True):
        inside = v > 12
        ax.text(v - 1 if inside else v + 1, bar.get_y() + bar.get_height() / 2, f"{v:.1f}",
                va="center", ha="right" if inside else "left", fontsize=9,
                color="white" if inside else "black")
    ax.axvline(100 * mapg, color="#d62728", lw=1.5, ls="--", label=f"mAPg {100 * mapg:.1f} %")
    ax.set_yticks(y, names, fontsize=9)
    ax.set_xlim(0, 105)
    ax.set_xlabel("AP (%), rectangle metric per object (category (objects))")
    ax.grid(axis="x", alpha=0.3)
    ax.legend(loc="lower right", fontsize=9)
    ax.set_title(title or "per-category AP", fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path, dpi=100)


# ----------------------------------------------------------------------------- sensitivity


#: (cap, rank decay) variants of the sensitivity table: at most ``cap`` grasps per predicted
#: category (None: no cap), each category's r-th grasp scored ``score * decay**r`` (None: off).
DECODE_VARIANTS = ((None, None), (1, None), (2, None), (None, 0.5), (None, 0.25), (None, 0.1))


def decoding_sensitivity(candidates: list[dict], gts, classes, instances,
                         to_eval_space: Callable[[int, np.ndarray], np.ndarray], *,
                         score_threshold: float, nms_iou: float, class_aware: bool = True,
                         keeps: Sequence[int] = KEEP_VALUES,
                         variants: Sequence[tuple] = DECODE_VARIANTS) -> list[dict]:
    """mAPg (and top-1 accuracy) for each NMS kind, (cap, rank decay) variant and number kept.

    Args:
      candidates: per image ``{"grasps" (K, 5), "classes" (K,), "scores" (K,)}`` (the device
        top-K, before NMS).
      gts, classes, instances: per image ground truth in the evaluation space.
      to_eval_space: ``(image index, rows in input pixels) -> rows in the evaluation space``.
      class_aware: the evaluated NMS kind (listed first; the other one follows).
      keeps: grasps kept per image (the first ``k`` ranked rows after NMS, decay and cap).
      variants: ``(max_per_class, rank_decay)`` pairs (see ``decode.select_grasps``).

    Returns rows ``{"nms", "max_per_class", "rank_decay", "keep", "mapg", "accuracy"}``.
    """
    out = []
    for aware in (class_aware, not class_aware):
        after_nms = [to_eval_space(i, decode.select_grasps(
            c["grasps"], c["classes"], c["scores"], score_threshold=score_threshold,
            nms_iou=nms_iou, class_aware=aware)) for i, c in enumerate(candidates)]
        for cap, decay in variants:  # decay and cap come after NMS, as in select_grasps
            ranked = [decode.rerank_rows(r, rank_decay=decay, max_per_class=cap)
                      for r in after_nms]
            for k in keeps:
                rows = [r[:k] for r in ranked]
                m = metrics.mapg(rows, gts, classes, instances)
                acc = metrics.rectangle_accuracy(rows, gts, k=1)["accuracy"]
                out.append({"nms": "per category" if aware else "class-agnostic",
                            "max_per_class": cap, "rank_decay": decay, "keep": int(k),
                            "mapg": m["mapg"], "accuracy": acc})
    return out


def _variant(row: dict) -> tuple:
    return row["nms"], row["max_per_class"], row.get("rank_decay")


def _variant_label(cap, decay) -> str:
    """``"no cap"``, ``"<= 1 per category"`` or ``"rank decay 0.25"``."""
    parts = [] if decay is None else [f"rank decay {decay:g}"]
    parts += [] if cap is None else [f"<= {cap} per category"]
    return ", ".join(parts) or "no cap"


def _variants_in_order(rows: list[dict]) -> list[tuple]:
    seen = []
    for r in rows:
        if _variant(r) not in seen:
            seen.append(_variant(r))
    return seen


def sensitivity_markdown(rows: list[dict]) -> str:
    """Markdown table: one line per (NMS, cap, rank decay) variant, one column per number
    kept."""
    keeps = sorted({r["keep"] for r in rows})
    head = "| NMS | per category | " + " | ".join(f"keep {k}" for k in keeps) + " |"
    lines = [head, "| --- | --- | " + " | ".join("---:" for _ in keeps) + " |"]
    for v in _variants_in_order(rows):
        cells = {r["keep"]: r["mapg"] for r in rows if _variant(r) == v}
        lines.append(f"| {v[0]} | {_variant_label(v[1], v[2])} | "
                     + " | ".join(f"{100 * cells[k]:.1f}" for k in keeps) + " |")
    return "\n".join(lines)


def format_sensitivity(rows: list[dict]) -> str:
    """The sensitivity table for the console (mAPg %)."""
    keeps = sorted({r["keep"] for r in rows})
    lines = [f"  {'mAPg % by grasps kept per image:':<42}" + " ".join(f"{k:>6}" for k in keeps)]
    for v in _variants_in_order(rows):
        cells = {x["keep"]: x["mapg"] for x in rows if _variant(x) == v}
        label = f"{v[0]} NMS, {_variant_label(v[1], v[2])}"
        lines.append(f"  {label:<42}" + " ".join(f"{100 * cells[k]:6.1f}" for k in keeps))
    return "\n".join(lines)


def write_category_files(report: dict, out_dir, *, title: str) -> dict:
    """``per_category.json``, ``per_category.md`` and ``per_category_ap.png`` in ``out_dir``
    for a report with ``per_category`` rows; returns their paths (empty without rows)."""
    rows = report.get("per_category")
    if not rows:
        return {}
    out_dir = Path(out_dir)
    mapg = report["mapg"]["mapg"]
    notes = [f"data: {report.get('data')} ({report.get('n_images')} images, compared in "
             f"{report.get('space')} pixels)",
             "AP: grasp-level, rectangle metric per object (angle < 30 deg, Jaccard > 0.25, "
             "right category; docs/evaluation.md)"]
    if report.get("decode"):
        notes.append(f"decoding: {report['decode']}")
    body = {"mapg": mapg, "per_category": rows, "sensitivity": report.get("sensitivity"),
            "decode": report.get("decode"), "data": report.get("data")}
    paths = {"json": out_dir / "per_category.json", "markdown": out_dir / "per_category.md",
             "png": out_dir / "per_category_ap.png"}
    atomic_write_text(paths["json"], json.dumps(body, indent=2) + "\n")
    atomic_write_text(paths["markdown"], category_markdown(
        rows, mapg, title=title, notes=notes, sensitivity=report.get("sensitivity")))
    plot_category_ap(rows, mapg, paths["png"], title=title)
    return {k: str(v) for k, v in paths.items()}
