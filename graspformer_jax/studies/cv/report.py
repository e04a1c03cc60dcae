"""The report of a cross-validation: ``cv.json`` (per-fold rows, mean +- sample standard
deviation over the finished folds (ddof 1), pooled accuracy over all test images, the
variants paired by fold), ``cv.md`` and ``cv.png``.
"""

from __future__ import annotations

import json
import statistics
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from graspformer_jax import configs as config_lib
from graspformer_jax import environment
from graspformer_jax.fileio import atomic_write_text
from graspformer_jax.studies.cv.plan import CV_JSON, CV_MD, CV_PNG, FOLD_FILENAME, CVPlan
from graspformer_jax.studies.stats import mean_std, pct, pct_pm_of, signed_points
from graspformer_jax.training.rundir import MACHINES_FILE, PRETRAIN_DIR
from graspformer_jax.viz import save_figure


def summarise(plan: CVPlan, records: Sequence[dict]) -> dict:
    """cv.json's content: per-fold rows, mean +- std over folds, pooled accuracy."""
    records = sorted(records, key=lambda r: r["fold"])
    out = {"recipe": plan.recipe, "overrides": list(plan.overrides), "src": plan.src,
           "more_sources": [m.src for m in plan.more], "split": plan.split,
           "n_folds": plan.n_folds, "seed": plan.seed,
           "folds_done": len(records), "complete": len(records) == plan.n_folds,
           "eval": config_lib.to_dict(plan.eval), "parameters": "final (latest checkpoint)",
           "folds": [{k: r[k] for k in ("fold", "accuracy", "top_k_accuracy", "n_images",
                                        "test_objects", "evaluated_step", "train_seconds",
                                        "wall_seconds", "load_average")} for r in records]}
    if not records:
        return out
    for key in ("accuracy", "top_k_accuracy"):
        m, s = mean_std([r[key] for r in records])
        out[key] = {"mean": m, "std": s}
    n = sum(r["n_images"] for r in records)
    out["pooled"] = {"n_images": n,
                     "accuracy": sum(r["accuracy"] * r["n_images"] for r in records) / n,
                     "top_k_accuracy": sum(r["top_k_accuracy"] * r["n_images"]
                                           for r in records) / n}
    grids = np.array([r["grid"]["accuracy"] for r in records], np.float64)
    out["grid"] = {"angles_deg": records[0]["grid"]["angles_deg"],
                   "jaccards": records[0]["grid"]["jaccards"],
                   "mean": grids.mean(0).tolist(), "std": (grids.std(0, ddof=1) if len(records)
                                                          > 1 else 0 * grids[0]).tolist()}
    m, s = mean_std([r["train_seconds"] for r in records])
    out["train_seconds"] = {"mean": m, "std": s, "max": max(r["train_seconds"] for r in records)}
    out["load_average_mean"] = statistics.fmean(r["load_average"]["mean"] for r in records)
    cpu = [r["cpu_seconds"] for r in records if r.get("cpu_seconds")]
    if cpu:  # wall time on the same machine when quiet, estimated as CPU time / cores
        out["quiet_fold_minutes_estimate"] = max(cpu) / (records[0]["cpu_count"] or 1) / 60
    out["failures"] = [{"fold": r["fold"], **f} for r in records for f in r["failures"]]
    out["variants"] = summarise_variants(records)
    out["parts"] = summarise_parts(records)
    return out


def summarise_parts(records: Sequence[dict]) -> dict:
    """Per source scored apart in every record (``parts``, a plan with further sources):
    mean +- std over folds of top-1 / top-k, the pooled values and the per-fold ones."""
    names = [n for n in (records[0].get("parts") or {}) if all(n in (r.get("parts") or {})
                                                               for r in records)]
    out = {}
    for name in names:
        rows = [r["parts"][name] for r in records]
        entry = {key: dict(zip(("mean", "std"), mean_std([p[key] for p in rows]), strict=True))
                 for key in ("accuracy", "top_k_accuracy")}
        n = sum(p["n_images"] for p in rows)
        entry["pooled"] = {"n_images": n, **{key: sum(p[key] * p["n_images"] for p in rows) / n
                                             for key in ("accuracy", "top_k_accuracy")}}
        entry["folds"] = [{"fold": r["fold"], **{k: p[k] for k in ("accuracy", "top_k_accuracy",
                                                                    "n_images")}}
                          for r, p in zip(records, rows, strict=True)]
        out[name] = entry
    return out


def parts_markdown(summary: dict) -> list[str]:
    """cv.md's lines for the sources scored apart (none for a single-source plan)."""
    parts = summary.get("parts") or {}
    if not parts:
        return []
    k = summary["eval"]["k"]
    lines = ["Each source's held-out block, scored apart (mean ± sample std over folds; "
             "pooled over its images):", "",
             f"| source | images | top-1 | top-{k} | pooled top-1 | per fold top-1 |",
             "|---|---|---|---|---|---|"]
    lines += [f"| {name} | {part_cells(p)}" for name, p in parts.items()]
    return [*lines, ""]


def part_cells(p: dict) -> str:
    """A source's cells of a parts table: images, top-1, top-k, pooled top-1, per fold top-1."""
    per_fold = " ".join(pct(f["accuracy"]) for f in p["folds"])
    return (f"{p['pooled']['n_images']} | {pct_pm_of(p['accuracy'])} % | "
            f"{pct_pm_of(p['top_k_accuracy'])} % | {pct(p['pooled']['accuracy'])} % | "
            f"{per_fold} |")


def summarise_variants(records: Sequence[dict]) -> dict:
    """Per variant present in every record: mean +- std of top-1 / top-k over folds, the
    paired difference to the headline evaluation (variant minus headline, per fold) and the
    per-fold values (``folds``), so that two runs' variants can be paired by fold too."""
    names = set.intersection(*(set(r.get("variants", {})) for r in records)) if records else set()
    out = {}
    for name in sorted(names):
        vs = [r["variants"][name] for r in records]
        entry = {"params": vs[0]["params"], "tta": vs[0]["tta"],
                 "vote_iou": vs[0].get("vote_iou")}
        for key in ("accuracy", "top_k_accuracy"):
            m, s = mean_std([v[key] for v in vs])
            dm, ds = mean_std([v[key] - r[key] for v, r in zip(vs, records, strict=True)])
            entry[key] = {"mean": m, "std": s, "diff_mean": dm, "diff_std": ds}
        entry["folds"] = [{"fold": r["fold"], "accuracy": v["accuracy"],
                           "top_k_accuracy": v["top_k_accuracy"]}
                          for v, r in zip(vs, records, strict=True)]
        entry["parts"] = summarise_parts([{"fold": r["fold"], "parts": v.get("parts")}
                                          for v, r in zip(vs, records, strict=True)])
        out[name] = entry
    return out


def variant_parts_markdown(summary: dict) -> list[str]:
    """cv.md's lines for each variant's sources scored apart (none when no variant of a
    plan with further sources has them)."""
    rows = [(name, source, p) for name, v in summary.get("variants", {}).items()
            for source, p in (v.get("parts") or {}).items()]
    if not rows:
        return []
    k = summary["eval"]["k"]
    lines = ["The variants, each source's held-out block apart:", "",
             f"| variant | source | images | top-1 | top-{k} | pooled top-1 | per fold top-1 |",
             "|---|---|---|---|---|---|---|"]
    lines += [f"| {name} | {source} | {part_cells(p)}" for name, source, p in rows]
    return [*lines, ""]


def _variant_top1_by_fold(summary: dict) -> dict[str, dict[int, float]]:
    """{variant name: {fold: top-1}} from a summary's ``variants`` (empty where none)."""
    return {name: {f["fold"]: f["accuracy"] for f in v["folds"]}
            for name, v in summary.get("variants", {}).items()}


def format_markdown(summary: dict) -> str:
    """cv.md: the headline, the command's settings and the per-fold table."""
    k = summary["eval"]["k"]
    lines = [f"# Cross-validation of `{summary['recipe']}`", "",
             f"{summary['n_folds']}-fold {summary['split']}-wise cross-validation on "
             + " and ".join(f"`{s}`" for s in [summary["src"], *summary.get("more_sources", [])])
             + f" (seed {summary['seed']}); overrides: "
             f"{' '.join(summary['overrides']) or 'none'}. Each fold trained from scratch and "
             "scored on its held-out images with its final parameters (latest checkpoint).",
             f"Folds finished: {summary['folds_done']} of {summary['n_folds']}.", ""]
    if "ensemble" in summary:
        e = summary["ensemble"]
        lines += [f"**An ensemble**, scored in each fold by the final parameters of "
                  f"{len(e['members'])} cross-validations of training seeds "
                  f"{', '.join(map(str, e['training_seeds']))} ({e['combination']}); its "
                  "training time a fold is the members' sum. Members: "
                  + ", ".join(f"`{m}`" for m in e["members"]) + ".", ""]
    if "accuracy" in summary:
        a, t = summary["accuracy"], summary["top_k_accuracy"]
        lines += [f"**top-1 {pct_pm_of(a)} %**, top-{k} "
                  f"{pct_pm_of(t)} % (mean ± sample std over "
                  f"folds); pooled over {summary['pooled']['n_images']} images: top-1 "
                  f"{pct(summary['pooled']['accuracy'])} %, top-{k} "
                  f"{pct(summary['pooled']['top_k_accuracy'])} %.", "",
                  f"Training per fold: {summary['train_seconds']['mean'] / 60:.1f} min mean, "
                  f"{summary['train_seconds']['max'] / 60:.1f} max (mean 1-min load average "
                  f"{summary['load_average_mean']:.1f})"
                  + (f"; CPU time / cores, the wall time when quiet, at most "
                     f"{summary['quiet_fold_minutes_estimate']:.1f} min a fold"
                     if "quiet_fold_minutes_estimate" in summary else "") + ".", ""]
    lines += parts_markdown(summary)
    if summary.get("machines"):
        lines += ["Trained on: " + "; ".join(f"{label} ({', '.join(runs)})" for label, runs
                                             in summary["machines"].items()) + ".", ""]
    if summary.get("variants"):
        lines += ["Other evaluations of the same final checkpoints (difference: variant minus "
                  "headline, per fold):", "",
                  f"| variant | params | TTA | box voting | top-1 | top-{k} | top-1 diff | "
                  f"top-{k} diff |", "|---|---|---|---|---|---|---|---|"]
        for name, v in summary["variants"].items():
            a, t = v["accuracy"], v["top_k_accuracy"]
            vote = "-" if v.get("vote_iou") is None else f"IoU > {v['vote_iou']:g}"
            lines.append(f"| {name} | {v['params']} | {v['tta'] or '-'} | {vote} | "
                         f"{pct_pm_of(a)} | {pct_pm_of(t)} | "
                         f"{signed_points(a['diff_mean'])} ± {pct(a['diff_std'])} | "
                         f"{signed_points(t['diff_mean'])} ± {pct(t['diff_std'])} |")
        lines.append("")
        lines += variant_parts_markdown(summary)
    per_variant = _variant_top1_by_fold(summary)
    held_out = "test scenes" if summary["split"] == "block" else "test objects"
    lines += [f"| fold | images | {held_out} | top-1 | top-{k} | "
              + "".join(f"top-1 {name} | " for name in per_variant) + "step | train min | load |",
              "|---|---|---|---|---|" + "---|" * len(per_variant) + "---|---|---|"]
    for r in summary["folds"]:
        lines.append(f"| {r['fold']} | {r['n_images']} | {', '.join(r['test_objects'])} | "
                     f"{pct(r['accuracy'])} | {pct(r['top_k_accuracy'])} | "
                     + "".join(f"{pct(by_fold[r['fold']])} | " if r["fold"] in by_fold
                               else "- | " for by_fold in per_variant.values())
                     + f"{r['evaluated_step']} | {r['train_seconds'] / 60:.1f} | "
                     f"{r['load_average']['mean']} |")
    if summary.get("failures"):
        lines += ["", "Top-1 failures:", ""]
        for f in summary["failures"]:
            extra = ", ".join(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}"
                              for k, v in f.items() if k not in ("fold", "id", "reason"))
            lines.append(f"- fold {f['fold']} {f.get('id')}: {f['reason']} ({extra})")
    return "\n".join(lines) + "\n"


def plot_folds(summary: dict, path: Path) -> Path:
    """cv.png: per-fold top-1 and top-k bars with the mean +- std bands, and the per-fold top-1
    of up to six variants as black markers; the title names the overrides."""
    import matplotlib  # here, not at the top: pyplot takes 1-3 s to import and picks a backend

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    folds = summary["folds"]
    k = summary["eval"]["k"]
    x = np.arange(len(folds))
    fig, ax = plt.subplots(figsize=(max(6.0, 1.2 * len(folds) + 3), 4.5))
    for offset, key, name, colour in ((-0.2, "accuracy", "top-1", "C0"),
                                      (0.2, "top_k_accuracy", f"top-{k}", "C1")):
        ax.bar(x + offset, [100 * r[key] for r in folds], width=0.4, color=colour,
               label=name, edgecolor="black", linewidth=0.5)
        if key in summary:
            m, s = 100 * summary[key]["mean"], 100 * summary[key]["std"]
            ax.axhline(m, color=colour, linestyle="--", linewidth=1)
            ax.axhspan(m - s, m + s, color=colour, alpha=0.12,
                       label=f"{name} mean ± std {m:.1f} ± {s:.1f} %")
    for marker, (name, by_fold) in zip("D^vs<>", _variant_top1_by_fold(summary).items(),
                                       strict=False):  # the first six variants
        ax.plot(x - 0.2, [100 * by_fold.get(r["fold"], np.nan) for r in folds], marker,
                color="black", markersize=6, linestyle="none", label=f"top-1, {name}")
    ax.set_xticks(x, [f"fold {r['fold']}\n({r['n_images']} img)" for r in folds])
    ax.set_ylim(0, 105)
    ax.set_ylabel("rectangle accuracy on held-out images (%)")
    ax.set_title(f"{summary['recipe']}: {summary['n_folds']}-fold {summary['split']}-wise CV "
                 f"({summary['folds_done']} folds done)\noverrides: "
                 f"{' '.join(summary['overrides']) or 'none'}", fontsize=10)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    return save_figure(fig, path, dpi=100)


def machines_used(workdir: Path, records: Sequence[dict]) -> dict[str, list[str]]:
    """``{machine label: ["pretraining", "fold 0", ...]}``: the machines the shared
    pretraining and each fold's training ran on (folds trained before machines were recorded
    are left out)."""
    runs = {"pretraining": environment.machines_of(workdir / PRETRAIN_DIR / MACHINES_FILE)}
    runs |= {f"fold {r['fold']}": r.get("machines") or [] for r in records}
    return environment.machines_by_label(runs)


def collect(plan: CVPlan, workdir: Path, extra: dict | None = None) -> dict:
    """Aggregate the finished folds into cv.json, cv.md and cv.png; returns the summary
    (``extra``: fields that replace or add to :func:`summarise`'s)."""
    records = [json.loads((workdir / f"fold{f.index}" / FOLD_FILENAME).read_text())
               for f in plan.folds if (workdir / f"fold{f.index}" / FOLD_FILENAME).is_file()]
    summary = summarise(plan, records) | {"machines": machines_used(workdir, records)}
    summary |= extra or {}
    atomic_write_text(workdir / CV_JSON, json.dumps(summary, indent=2) + "\n")
    atomic_write_text(workdir / CV_MD, format_markdown(summary))
    if records:
        plot_folds(summary, workdir / CV_PNG)
    return summary
