"""Sweeps: a grid (or a list) of config points, each trained over the same seeds, optionally
cross-validated, and one results table that compares like with like.

* Planning: ``parse_grid`` / ``parse_point`` -> ``plan_runs`` (cartesian product or explicit
  points). Every point uses the **same** seeds ``seed, seed + 1, ..., seed + n_seeds - 1``
  (unless ``loop.seed`` is itself swept), so two points differ only by their values.
* A point's replicates: one training run per seed (``<out>/runs/<NNN>-<name>/seed<S>``, scored
  by its final validation accuracy on the recipe's own split), or with ``cv_folds = K`` one
  K-fold cross-validation per seed (``.../cv-seed<S>``, ``studies.cv``: every fold scored with
  its final parameters on its held-out images).
* Bookkeeping: a finished replicate is skipped, an interrupted one resumed from its last
  checkpoint (or redone when it had none), a diverged one recorded; the tables are rewritten
  after every replicate.
* Tables (``results.csv``, ``results.md``, ``results.png``): per point the mean +- sample std of
  the held-out top-1 and top-k over its replicates, and the mean **unweighted** loss terms
  (box, angle, class, conf: the weighted total is not comparable across different weights, so it
  is never shown or ranked). The best-on-validation accuracy is not reported (optimistic).
"""

from __future__ import annotations

import csv
import io
import itertools
import json
import re
import textwrap
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from graspformer_jax import configs as config_lib
from graspformer_jax.configs import LOSS_TERMS
from graspformer_jax.fileio import atomic_write_text
from graspformer_jax.studies import cv, pretrain
from graspformer_jax.studies.stats import mean_std, pct_pm
from graspformer_jax.training import loop
from graspformer_jax.training.logging import read_jsonl
from graspformer_jax.training.rundir import CONFIG_FILE, DIVERGED_FILE, METRICS_FILE, RESULT_FILE
from graspformer_jax.viz import save_figure

SWEEP_FILENAME = "sweep.json"


@dataclass(frozen=True)
class SweepRun:
    """One planned point: its index, its name, the swept ``key=value`` overrides."""

    index: int
    name: str
    assignments: tuple[tuple[str, str], ...]

    def overrides(self) -> list[str]:
        return [f"{k}={v}" for k, v in self.assignments]

    def dirname(self) -> str:
        return f"{self.index:03d}-{self.name}"


@dataclass(frozen=True)
class SweepSpec:
    """What every point shares: the recipe, the common overrides, the seeds, the protocol."""

    recipe: str
    overrides: tuple[str, ...] = ()
    seed: int = 0
    n_seeds: int = 1
    cv_folds: int | None = None
    cv_split: str = "object"
    cv_src: str | None = None

    def seeds(self) -> list[int]:
        return [self.seed + j for j in range(self.n_seeds)]


# ----------------------------------------------------------------------------- planning


def parse_grid(items: list[str]) -> list[tuple[str, list[str]]]:
    """``["a.b=1,2", ...]`` -> ``[("a.b", ["1", "2"]), ...]`` (``|`` splits when present)."""
    grid = []
    for item in items:
        if "=" not in item:
            raise config_lib.ConfigError(f"--grid {item!r} must look like key=v1,v2,...")
        key, text = item.split("=", 1)
        values = [v.strip() for v in text.split("|" if "|" in text else ",")]
        if not key.strip() or not all(values):
            raise config_lib.ConfigError(f"--grid {item!r}: empty key or value")
        if key in dict(grid):
            raise config_lib.ConfigError(f"--grid key {key!r} given twice")
        grid.append((key.strip(), values))
    return grid


def parse_point(text: str) -> tuple[tuple[str, str], ...]:
    """``"K=V;K=V"`` -> ``(("K", "V"), ...)``."""
    out = []
    for part in (p.strip() for p in text.split(";")):
        if not part:
            continue
        if "=" not in part:
            raise config_lib.ConfigError(f"--point {text!r}: {part!r} must look like key=value")
        key, value = part.split("=", 1)
        out.append((key.strip(), value.strip()))
    if not out:
        raise config_lib.ConfigError(f"--point {text!r} is empty")
    return tuple(out)


def run_name(assignments) -> str:
    text = "-".join(f"{k.rsplit('.', 1)[-1]}={v}" for k, v in assignments)
    return re.sub(r"[^A-Za-z0-9=._-]+", "_", text)[:80] or "run"


def plan_runs(grid: list[tuple[str, list[str]]], points: list[tuple]) -> list[SweepRun]:
    """The ordered list of points of a grid (cartesian product) or of explicit points."""
    if grid and points:
        raise config_lib.ConfigError("use either --grid or --point, not both")
    if grid:
        keys = [k for k, _ in grid]
        combos = [tuple(zip(keys, values, strict=True))
                  for values in itertools.product(*(v for _, v in grid))]
    elif points:
        combos = list(points)
    else:
        raise config_lib.ConfigError("nothing to sweep: give --grid KEY=V1,V2 or --point")
    return [SweepRun(i, run_name(c), c) for i, c in enumerate(combos)]


def point_overrides(spec: SweepSpec, run: SweepRun, seed: int) -> list[str]:
    """The common overrides, the replicate's seed (unless swept), then the swept values."""
    swept = {k for k, _ in run.assignments}
    seed_override = [] if "loop.seed" in swept else [f"loop.seed={seed}"]
    return list(spec.overrides) + seed_override + run.overrides()


def run_config(spec: SweepSpec, run: SweepRun, seed: int) -> config_lib.TrainConfig:
    """A replicate's config: the same for every point but the swept values."""
    return config_lib.build_config(spec.recipe, point_overrides(spec, run, seed))


def replicate_dir(out: Path, spec: SweepSpec, run: SweepRun, seed: int) -> Path:
    kind = "cv-seed" if spec.cv_folds else "seed"
    return out / "runs" / run.dirname() / f"{kind}{seed}"


# ----------------------------------------------------------------------------- replicates


def run_status(workdir: Path, cfg: config_lib.TrainConfig) -> str:
    """``new``, ``finished``, ``diverged``, ``interrupted`` (raises on a config mismatch)."""

    config_path = workdir / CONFIG_FILE
    if not config_path.exists():
        return "new"
    diff = config_lib.config_diff(config_lib.load_config(config_path), cfg)
    if diff:
        raise config_lib.ConfigError(
            f"{workdir}: an earlier sweep ran this run with other values at {', '.join(diff)}; "
            "use another --workdir for a different sweep")
    if (workdir / RESULT_FILE).exists():
        return "finished"
    if (workdir / DIVERGED_FILE).exists():
        return "diverged"
    return "interrupted"


def _last_val(workdir: Path) -> dict:
    vals = [r for r in read_jsonl(workdir / METRICS_FILE) if r.get("kind") == "val"]
    return vals[-1] if vals else {}


def train_replicate(cfg, workdir: Path, log: Callable[[str], None]) -> list[dict]:
    """Train (skip, resume) one seed; returns one value record: the **final** validation
    top-1 / top-k and the final unweighted loss terms (or the divergence message); a config
    that pretrains trains its pretraining first (``studies.pretrain.train``)."""
    status = run_status(workdir, cfg)
    if status == "new" or status == "interrupted":
        t0 = time.perf_counter()
        try:
            pretrain.train(cfg, workdir, resume=status == "interrupted", log=log)
            status = "finished"
        except loop.TrainingDiverged as err:
            status = "diverged"
            atomic_write_text(workdir / DIVERGED_FILE, json.dumps(
                {"message": str(err), "seconds": round(time.perf_counter() - t0, 2)}))
            log(f"diverged: {err}")
    else:
        log(f"{status} earlier, skipped")
    if status == "diverged":
        info = json.loads((workdir / DIVERGED_FILE).read_text())
        return [{"status": "diverged", "message": info["message"], "seconds": info["seconds"]}]
    result = json.loads((workdir / RESULT_FILE).read_text())
    val = _last_val(workdir)
    return [{"status": "finished", "accuracy": result["val_accuracy"],
             "top_k_accuracy": val.get("top_k_accuracy"), "seconds": result["seconds"],
             **{k: result["final_losses"].get(k) for k in LOSS_TERMS}}]


def cv_replicate(spec: SweepSpec, run: SweepRun, seed: int, workdir: Path,
                 log: Callable[[str], None]) -> list[dict]:
    """Cross-validate one seed (``studies.cv``); one value record per fold."""
    plan = cv.make_plan(spec.recipe, point_overrides(spec, run, seed),
                        src=spec.cv_src or cv.DEFAULT_SOURCE, split=spec.cv_split,
                        n_folds=spec.cv_folds, seed=0)
    cv.run_cv(plan, workdir, log=log)
    rows = []
    for f in range(plan.n_folds):
        r = json.loads((workdir / f"fold{f}" / cv.FOLD_FILENAME).read_text())
        rows.append({"status": "finished", "fold": f, "accuracy": r["accuracy"],
                     "top_k_accuracy": r["top_k_accuracy"], "seconds": r["train_seconds"],
                     **{k: r["final_losses"].get(k) for k in LOSS_TERMS}})
    return rows


# ----------------------------------------------------------------------------- tables


def point_row(run: SweepRun, values: list[dict], n_expected: int) -> dict:
    """One table row: the swept values, n, mean +- std of top-1 / top-k, mean loss terms."""
    ok = [v for v in values if v["status"] == "finished"]
    row = {"run": run.dirname(), **dict(run.assignments), "n": len(ok),
           "status": ("diverged" if any(v["status"] == "diverged" for v in values) else
                      "finished" if len(ok) == n_expected else "partial")}
    for key in ("accuracy", "top_k_accuracy"):
        row[f"{key}_mean"], row[f"{key}_std"] = mean_std(v.get(key) for v in ok)
    for key in LOSS_TERMS + ("seconds",):
        row[key] = mean_std(v.get(key) for v in ok)[0]
    messages = [v["message"] for v in values if v["status"] == "diverged"]
    if messages:
        row["message"] = messages[0]
    row["values"] = [v.get("accuracy") for v in ok]
    return row


COLUMNS = ("accuracy_mean", "accuracy_std", "top_k_accuracy_mean", "top_k_accuracy_std",
           *LOSS_TERMS, "seconds")


def _fmt(value) -> str:
    if value is None:
        return ""
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def write_tables(out: Path, rows: list[dict], swept_keys: list[str], title: str,
                 protocol: str) -> None:
    """results.csv, results.md and results.png in ``out`` (atomic writes)."""
    cols = ["run", "status", *swept_keys, "n", *COLUMNS]
    if any("message" in r for r in rows):
        cols.append("message")
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for r in rows:
        writer.writerow({c: r.get(c) for c in cols})
    atomic_write_text(out / "results.csv", buf.getvalue())

    head = ["run", "status", *swept_keys, "n", "top-1 % (mean ± std)", "top-k % (mean ± std)",
            *(f"{t} (unweighted)" for t in LOSS_TERMS), "s per replicate"]
    lines = [f"# {title}", "", protocol, "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r["run"], r["status"], *(r.get(k, "") for k in swept_keys), r["n"],
                 pct_pm(r["accuracy_mean"], r["accuracy_std"]),
                 pct_pm(r["top_k_accuracy_mean"], r["top_k_accuracy_std"]),
                 *(_fmt(r.get(t)) for t in LOSS_TERMS), _fmt(r.get("seconds"))]
        lines.append("| " + " | ".join(str(c).replace("|", "/") for c in cells) + " |")
    atomic_write_text(out / "results.md", "\n".join(lines) + "\n")
    plot_sweep([r["run"] for r in rows], [r["accuracy_mean"] for r in rows],
               [r["accuracy_std"] for r in rows], out / "results.png", title=title,
               values=[r["values"] for r in rows], ylabel=protocol.split(":")[0])


def plot_sweep(labels: Sequence[str], means: Sequence[float | None],
               stds: Sequence[float | None], png_path: str | Path, *, title: str = "",
               values: Sequence[Sequence[float]] | None = None,
               ylabel: str = "top-1 rectangle accuracy") -> Path:
    """One bar per sweep point: the mean accuracy with a +-std error bar and the replicates
    as dots. A point without a value is a hatched outline labelled "n/a"; a zero-accuracy bar
    is drawn as an outlined sliver labelled "0.0" so that it stays visible. Long labels and the
    title are wrapped, never clipped."""
    import matplotlib  # here, not at the top: pyplot takes 1-3 s to import and picks a backend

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


def protocol_text(spec: SweepSpec) -> str:
    seeds = ", ".join(str(s) for s in spec.seeds())
    if spec.cv_folds:
        return (f"held-out top-1 over {spec.cv_folds}-fold {spec.cv_split}-wise CV: every fold "
                f"scored with its final parameters; seeds {seeds} for every point, mean ± "
                "sample std over folds × seeds")
    return (f"final validation top-1 (the recipe's own split): seeds {seeds} for every point, "
            "mean ± sample std over seeds; the best-on-validation value is not used")


def sweep(spec: SweepSpec, runs: list[SweepRun], out: Path, *,
          log: Callable[[str], None] = print) -> list[dict]:
    """Run (or skip / resume) every replicate of every point in order; returns the rows."""
    out.mkdir(parents=True, exist_ok=True)
    for run in runs:  # validate every config first
        run_config(spec, run, spec.seed)
    swept_keys = list(dict.fromkeys(k for r in runs for k, _ in r.assignments))
    plan = {"recipe": spec.recipe, "set": list(spec.overrides), "seeds": spec.seeds(),
            "cv_folds": spec.cv_folds, "cv_split": spec.cv_split, "cv_src": spec.cv_src,
            "runs": [{"dir": r.dirname(), "set": r.overrides()} for r in runs]}
    atomic_write_text(out / SWEEP_FILENAME, json.dumps(plan, indent=2) + "\n")
    title = f"sweep of {spec.recipe} over {', '.join(swept_keys)}"
    rows = []
    for run in runs:
        values = []
        for j, seed in enumerate(spec.seeds()):
            head = f"[{run.index + 1}/{len(runs)} seed {j + 1}/{spec.n_seeds}] {run.dirname()}"
            workdir = replicate_dir(out, spec, run, seed)

            def say(text: str, h: str = head) -> None:
                log(f"{h} {text}")

            say(f"{' '.join(run.overrides())} seed {seed}")
            if spec.cv_folds:
                values += cv_replicate(spec, run, seed, workdir, say)
            else:
                values += train_replicate(run_config(spec, run, seed), workdir, say)
        rows.append(point_row(run, values, spec.n_seeds * (spec.cv_folds or 1)))
        write_tables(out, rows, swept_keys, title, protocol_text(spec))
    log(f"sweep: {len(rows)} points; results in {out / 'results.md'} (also .csv, .png)")
    return rows
