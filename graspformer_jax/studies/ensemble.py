"""Cross-validation of an ensemble (``experiments.cv --ensemble DIR DIR ...``).

The members are finished cross-validations of one recipe, data, folds and evaluation that
differ only in the training seed (checked as :mod:`.seeds` checks what it pools). Each fold is
scored on its held-out images by the ensemble of the members' final parameters of that fold
(``inference.live.ensemble_from_params``: the raw head outputs averaged cell by cell, then
decoded once); nothing is trained. Written like one cross-validation, in its own workdir:
``fold<i>/fold.json``, ``cv.json`` (with an ``ensemble`` record), ``cv.md``, ``cv.png`` and
``ensemble.json``. A fold's ``train_seconds`` is its members' sum, what the ensemble cost.
"""

from __future__ import annotations

import json
import statistics
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from graspformer_jax import environment
from graspformer_jax.fileio import atomic_write_text
from graspformer_jax.studies import seeds as seed_pools
from graspformer_jax.studies.cv.plan import (
    FOLD_FILENAME,
    CVError,
    CVPlan,
    load_plan,
    save_or_check_plan,
)
from graspformer_jax.studies.cv.report import collect
from graspformer_jax.studies.cv.score import add_variants, evaluate_fold, parse_variant

ENSEMBLE_JSON = "ensemble.json"
COMBINATION = "raw head outputs averaged cell by cell, decoded once"


def ensemble_record(dirs: Sequence[Path]) -> dict:
    """``ensemble.json``'s content: the members (finished CVs that differ only in the
    training seed; CVError otherwise), their training seeds and how they are combined."""
    if len(dirs) < 2:
        raise CVError(f"--ensemble needs 2 or more finished cross-validations, got {len(dirs)}")
    summaries = [seed_pools.load_summary(Path(d)) for d in dirs]
    seeds = [seed_pools.training_seed(s) for s in summaries]
    seed_pools.check_poolable(summaries, seeds)
    return {"members": [str(d) for d in dirs], "training_seeds": seeds,
            "overrides": seed_pools.other_overrides(summaries[0]), "combination": COMBINATION}


def member_train_dirs(dirs: Sequence[Path], fold: int) -> list[Path]:
    """Each member CV's training run of ``fold``."""
    return [Path(d) / f"fold{fold}" / "train" for d in dirs]


def fold_record(plan: CVPlan, fold: int, dirs: Sequence[Path], out_dir: Path | None) -> dict:
    """One fold's ``fold.json`` record: the ensemble's evaluation of the fold, with the
    members' training costs summed (time) or averaged (load)."""
    train_dirs = member_train_dirs(dirs, fold)
    members = [json.loads((Path(d) / f"fold{fold}" / FOLD_FILENAME).read_text()) for d in dirs]
    t0 = time.perf_counter()
    result = evaluate_fold(plan, fold, train_dirs[0], out_dir, None, train_dirs[1:])
    loads = [m["load_average"] for m in members]
    return {"fold": fold, "test_ids": list(plan.folds[fold].test_ids),
            "test_objects": list(plan.folds[fold].test_objects),
            "members": [str(t) for t in train_dirs],
            "train_seconds": sum(m["train_seconds"] for m in members),
            "wall_seconds": sum(m["wall_seconds"] for m in members),
            "eval_seconds": round(time.perf_counter() - t0, 2),
            "load_average": {"mean": round(statistics.fmean(x["mean"] for x in loads), 2),
                             "max": max(x["max"] for x in loads),
                             "samples": sum(x["samples"] for x in loads)},
            "cpu_count": members[0].get("cpu_count"),
            "cpu_seconds": sum(m.get("cpu_seconds") or 0.0 for m in members) or None,
            "machines": environment.distinct_machines(
                [x for m in members for x in m.get("machines") or []]),
            **result}


def run_ensemble(dirs: Sequence[Path], workdir: Path, *, variants: Sequence[str] = (),
                 log: Callable[[str], None] = print) -> dict:
    """Score every fold's ensemble of ``dirs`` (finished CVs) in ``workdir``, skipping the
    folds done earlier (adding the ``variants`` they lack); returns the summary."""
    for v in variants:
        parse_variant(v)  # bad variants fail before any work
    meta = ensemble_record(dirs)
    plan = load_plan(Path(dirs[0]))
    save_or_check_plan(plan, workdir)
    written = workdir / ENSEMBLE_JSON
    if written.is_file() and json.loads(written.read_text()) != meta:
        raise CVError(f"{written}: an ensemble of other members is here; choose a new --workdir")
    atomic_write_text(written, json.dumps(meta, indent=2) + "\n")
    for f in plan.folds:
        done = workdir / f"fold{f.index}" / FOLD_FILENAME
        fresh = not done.is_file()
        record = (fold_record(plan, f.index, dirs, workdir / f"fold{f.index}" / "eval")
                  if fresh else json.loads(done.read_text()))
        first, *others = member_train_dirs(dirs, f.index)
        if add_variants(record, plan, f.index, first, variants, others) or fresh:
            atomic_write_text(done, json.dumps(record, indent=2) + "\n")
        log(f"fold {f.index}: ensemble of {len(dirs)}: top-1 {record['accuracy']:.3f}, top-"
            f"{plan.eval.k} {record['top_k_accuracy']:.3f} on {record['n_images']} images")
    return collect(plan, workdir, _summary_fields(meta))


def _summary_fields(meta: dict) -> dict:
    """What an ensemble's cv.json says beyond :func:`.cv.report.summarise`'s fields."""
    return {"ensemble": meta, "overrides": meta["overrides"]}


def collect_workdir(workdir: Path) -> dict:
    """``cv.report.collect`` of ``workdir``'s plan, keeping its ensemble record when it holds one
    (``experiments.cv --collect``)."""
    written = Path(workdir) / ENSEMBLE_JSON
    extra = _summary_fields(json.loads(written.read_text())) if written.is_file() else None
    return collect(load_plan(Path(workdir)), Path(workdir), extra)
