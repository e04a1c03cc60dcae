"""One recipe cross-validated with several training seeds, pooled.

On 14 images a fold, two training seeds of the same recipe and folds differ by up to two
images a fold (docs/accuracy.md, "The headline's seed noise"), as much as the levers that were
compared with single-seed runs. This module pools finished cross-validations
(``cv.json`` summaries, :func:`.cv.report.summarise`) that share the recipe, the overrides
other than ``loop.seed``, the data, the folds and the evaluation, and differ only in the
training seed:

* ``accuracy``: mean and sample std over all fold-runs (folds x seeds), the std of the
  per-seed means (``seed_std``), and the mean over folds of each fold's std across seeds
  (``fold_seed_std``: the seed noise of one fold's figure);
* ``per_seed``: each seed's mean and std over folds, and its per-fold values;
* ``per_fold``: each fold's mean over seeds;
* ``variants``: the same for every variant present in all summaries.

Written as ``<workdir>/seeds.json``, ``seeds.md`` and ``seeds.png``
(``experiments.cv --train-seeds`` or ``--pool``).
"""

from __future__ import annotations

import json
import statistics
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from graspformer_jax import configs as config_lib
from graspformer_jax.fileio import atomic_write_json, atomic_write_text
from graspformer_jax.studies.cv.plan import CV_JSON, CVError
from graspformer_jax.studies.stats import mean_std, pct, pct_pm_of
from graspformer_jax.viz import save_figure

SEEDS_JSON, SEEDS_MD, SEEDS_PNG = "seeds.json", "seeds.md", "seeds.png"
SEED_KEY = "loop.seed"
#: What must be equal in every pooled summary (besides the overrides other than loop.seed).
SHARED_KEYS = ("recipe", "src", "split", "n_folds", "seed", "eval")


def parse_seeds(text: str) -> list[int]:
    """``"0,1,2"`` -> ``[0, 1, 2]``: distinct non-negative integers, at least one."""
    try:
        seeds = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise CVError(f"--train-seeds {text!r}: use comma-separated integers, e.g. 0,1,2") from None
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise CVError(f"--train-seeds {text!r}: give distinct non-negative integers, e.g. 0,1")
    return seeds


def _is_seed_override(text: str) -> bool:
    return text.split("=", 1)[0].strip() == SEED_KEY


def seed_overrides(overrides: Sequence[str], seed: int) -> list[str]:
    """The overrides of the CV with training seed ``seed`` (refused when they already set
    ``loop.seed``: the seeds come from ``--train-seeds``)."""
    if any(_is_seed_override(o) for o in overrides):
        raise CVError(f"--set {SEED_KEY}=... and --train-seeds both set the training seed; "
                      "drop the --set")
    return [*overrides, f"{SEED_KEY}={seed}"]


def seed_workdir(workdir: Path, seed: int) -> Path:
    """Where the CV of training seed ``seed`` lives: ``<workdir>/seed<seed>``."""
    return Path(workdir) / f"seed{seed}"


def training_seed(summary: dict) -> int:
    """The ``loop.seed`` a summary's folds were trained with (its overrides on its recipe)."""
    return config_lib.build_config(summary["recipe"], summary["overrides"]).loop.seed


def load_summary(path: Path) -> dict:
    """A finished CV's summary from its workdir (or its ``cv.json``); a clear error otherwise."""
    path = Path(path)
    file = path / CV_JSON if path.is_dir() else path
    try:
        summary = json.loads(file.read_text())
    except FileNotFoundError:
        raise CVError(f"{file}: no cross-validation summary (run experiments.cv there)") from None
    except json.JSONDecodeError as err:
        raise CVError(f"{file}: not valid JSON ({err.msg}, line {err.lineno})") from None
    if not isinstance(summary, dict) or not summary.get("complete"):
        raise CVError(f"{file}: the cross-validation is not finished "
                      f"({summary.get('folds_done', 0) if isinstance(summary, dict) else 0} "
                      "folds done)")
    return summary


def other_overrides(summary: dict) -> list[str]:
    """A summary's overrides without ``loop.seed``."""
    return [o for o in summary["overrides"] if not _is_seed_override(o)]


def check_poolable(summaries: Sequence[dict], seeds: Sequence[int]) -> None:
    """Same recipe, data, folds, evaluation and non-seed overrides; distinct training seeds
    (``seeds``, one per summary)."""
    if not summaries:
        raise CVError("nothing to pool")
    first = summaries[0]
    for s in summaries[1:]:
        for key in SHARED_KEYS:
            if s[key] != first[key]:
                raise CVError(f"cannot pool: {key} differs ({first[key]!r} vs {s[key]!r})")
        if other_overrides(s) != other_overrides(first):
            raise CVError(f"cannot pool: overrides other than {SEED_KEY} differ "
                          f"({other_overrides(first)} vs {other_overrides(s)})")
        if [f["test_objects"] for f in s["folds"]] != [f["test_objects"] for f in first["folds"]]:
            raise CVError("cannot pool: the folds hold different test objects")
    if len(set(seeds)) != len(seeds):
        raise CVError(f"cannot pool: training seeds repeat ({list(seeds)})")


def _fold_values(entries: Sequence[dict], key: str) -> list[list[float]]:
    """(seeds, folds) values of ``key`` from entries that each hold per-fold ``folds``."""
    return [[f[key] for f in e["folds"]] for e in entries]


def _pool_values(by_seed: list[list[float]]) -> dict:
    """(seeds, folds) values -> mean/std over all fold-runs, seed_std, fold_seed_std."""
    values = np.asarray(by_seed, np.float64)
    mean, std = mean_std(values.ravel())
    seed_means = values.mean(axis=1)
    out = {"mean": mean, "std": std, "seed_std": mean_std(seed_means)[1],
           "seed_means": seed_means.tolist()}
    if len(values) > 1:
        out["fold_seed_std"] = float(values.std(axis=0, ddof=1).mean())
    return out


def pool_summaries(summaries: Sequence[dict]) -> dict:
    """seeds.json's content from finished CV summaries that differ only in the training seed
    (sorted by seed). Accuracies are fractions in [0, 1]."""
    seeds = [training_seed(s) for s in summaries]
    check_poolable(summaries, seeds)
    seeds, summaries = zip(*sorted(zip(seeds, summaries, strict=True), key=lambda p: p[0]),
                           strict=True)
    first = summaries[0]
    by_seed = {key: _fold_values(summaries, key) for key in ("accuracy", "top_k_accuracy")}
    fold_means = np.mean(by_seed["accuracy"], axis=0)
    out = {key: first[key] for key in SHARED_KEYS}
    out |= {"overrides": other_overrides(first), "seeds": list(seeds),
            "fold_runs": sum(len(s["folds"]) for s in summaries),
            "n_images": sum(s["pooled"]["n_images"] for s in summaries),
            "accuracy": _pool_values(by_seed["accuracy"]),
            "top_k_accuracy": _pool_values(by_seed["top_k_accuracy"]),
            "per_seed": [{"seed": seed, "accuracy": s["accuracy"],
                          "top_k_accuracy": s["top_k_accuracy"], "folds": folds,
                          "machines": list(s.get("machines") or {})}
                         for seed, s, folds in zip(seeds, summaries, by_seed["accuracy"],
                                                   strict=True)],
            "per_fold": [{"fold": f["fold"], "test_objects": f["test_objects"],
                          "accuracy": float(m)} for f, m in zip(first["folds"], fold_means,
                                                                strict=True)]}
    names = set.intersection(*(set(s.get("variants", {})) for s in summaries))
    out["variants"] = {name: _pool_variant([s["variants"][name] for s in summaries])
                       for name in sorted(names)}
    return out


def _pool_variant(entries: Sequence[dict]) -> dict:
    """One variant over seeds: top-1 as the headline when every summary kept its per-fold
    values, with the pooled top-k under ``top_k_accuracy`` when every fold kept that too;
    otherwise (summaries written before they were kept) only the per-seed means and their
    mean (``std`` None)."""
    if all("folds" in e for e in entries):
        out = _pool_values(_fold_values(entries, "accuracy"))
        if all("top_k_accuracy" in f for e in entries for f in e["folds"]):
            out["top_k_accuracy"] = _pool_values(_fold_values(entries, "top_k_accuracy"))
        return out
    means = [e["accuracy"]["mean"] for e in entries]
    return {"mean": statistics.fmean(means), "std": None, "seed_std": mean_std(means)[1],
            "seed_means": means}


def _variant_row(name: str, v: dict) -> str:
    """One row of seeds.md's variant table: pooled top-1, pooled top-k, per-seed top-1."""
    if v["std"] is None:
        top1 = f"{pct(v['mean'])} (per-fold values not kept in every summary)"
    else:
        top1 = pct_pm_of(v)
    t = v.get("top_k_accuracy")
    top_k = pct_pm_of(t) if t else "not kept"
    return f"| {name} | {top1} | {top_k} | {' / '.join(pct(m) for m in v['seed_means'])} |"


def format_markdown(pooled: dict) -> str:
    """seeds.md: the pooled headline, one row per seed, one per fold."""
    a, t, k = pooled["accuracy"], pooled["top_k_accuracy"], pooled["eval"]["k"]
    seeds = ", ".join(map(str, pooled["seeds"]))
    lines = [f"# Cross-validation of `{pooled['recipe']}` over training seeds {seeds}", "",
             f"{pooled['n_folds']}-fold {pooled['split']}-wise on `{pooled['src']}` (fold seed "
             f"{pooled['seed']}); overrides besides {SEED_KEY}: "
             f"{' '.join(pooled['overrides']) or 'none'}; final parameters.", "",
             f"**top-1 {pct_pm_of(a)} %** (mean ± sample std over "
             f"{pooled['fold_runs']} fold-runs, {pooled['n_images']} image evaluations), "
             f"top-{k} {pct_pm_of(t)} %. Std of the per-seed means: "
             f"{pct(a['seed_std'])} points"
             + (f"; a fold's std across seeds, mean over folds: {pct(a['fold_seed_std'])} "
                "points" if "fold_seed_std" in a else "") + ".", "",
             f"| training seed | top-1 | top-{k} | top-1 per fold | trained on |",
             "|---|---|---|---|---|"]
    for s in pooled["per_seed"]:
        lines.append(f"| {s['seed']} | {pct_pm_of(s['accuracy'])} | "
                     f"{pct_pm_of(s['top_k_accuracy'])} | "
                     f"{' / '.join(pct(v) for v in s['folds'])} | "
                     f"{'; '.join(s.get('machines') or ['not recorded'])} |")
    lines += ["", "| fold | test objects | top-1, mean over seeds |", "|---|---|---|"]
    lines += [f"| {f['fold']} | {', '.join(f['test_objects'])} | {pct(f['accuracy'])} |"
              for f in pooled["per_fold"]]
    if pooled["variants"]:
        lines += ["", f"| variant | top-1 over fold-runs | top-{k} over fold-runs | "
                  "top-1 per-seed means |", "|---|---|---|---|"]
        lines += [_variant_row(name, v) for name, v in pooled["variants"].items()]
    return "\n".join(lines) + "\n"


def plot_seeds(pooled: dict, path: Path) -> Path:
    """seeds.png: per fold, each seed's top-1 as a marker and the mean over seeds as a bar,
    with the pooled mean +- std band."""
    import matplotlib  # here, not at the top: pyplot takes 1-3 s to import and picks a backend

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    folds = pooled["per_fold"]
    x = np.arange(len(folds))
    fig, ax = plt.subplots(figsize=(max(6.0, 1.2 * len(folds) + 3), 4.5))
    ax.bar(x, [100 * f["accuracy"] for f in folds], width=0.6, color="C0", alpha=0.5,
           edgecolor="black", linewidth=0.5, label="top-1, mean over seeds")
    n = len(pooled["per_seed"])
    for j, (s, marker) in enumerate(zip(pooled["per_seed"], "os^Dv<>", strict=False)):
        dx = (j - (n - 1) / 2) * 0.12
        ax.plot(x + dx, [100 * v for v in s["folds"]], marker, color=f"C{j + 1}",
                linestyle="none", markersize=7, markeredgecolor="black",
                label=f"seed {s['seed']}: {pct(s['accuracy']['mean'])} %")
    m, sd = 100 * pooled["accuracy"]["mean"], 100 * pooled["accuracy"]["std"]
    ax.axhline(m, color="C0", linestyle="--", linewidth=1)
    ax.axhspan(m - sd, m + sd, color="C0", alpha=0.1, label=f"mean ± std {m:.1f} ± {sd:.1f} %")
    ax.set_xticks(x, [f"fold {f['fold']}" for f in folds])
    ax.set_ylim(0, 105)
    ax.set_ylabel("top-1 rectangle accuracy on held-out images (%)")
    overrides = " ".join(pooled["overrides"])
    ax.set_title(f"{pooled['recipe']}{' ' + overrides if overrides else ''}: "
                 f"{pooled['n_folds']}-fold {pooled['split']}-wise CV, "
                 f"training seeds {', '.join(map(str, pooled['seeds']))}", fontsize=10)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    return save_figure(fig, path, dpi=100)


def write_report(summaries: Sequence[dict], workdir: Path) -> dict:
    """Pool ``summaries`` into ``<workdir>/seeds.json``, ``seeds.md``, ``seeds.png``."""
    pooled = pool_summaries(summaries)
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(workdir / SEEDS_JSON, pooled, indent=2)
    atomic_write_text(workdir / SEEDS_MD, format_markdown(pooled))
    plot_seeds(pooled, workdir / SEEDS_PNG)
    return pooled
