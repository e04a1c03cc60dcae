"""K-fold cross-validation of a recipe: each fold trained from scratch, scored with its final
parameters on its held-out images.

    python -m experiments.cv --recipe cornell_sample_cpu --workdir runs/cv_cpu
    python -m experiments.cv --recipe cornell_sample_cpu --workdir runs/cv_cpu --jobs 2
    python -m experiments.cv --recipe cornell_sample_cpu --workdir runs/cv_cpu --fold 3
    python -m experiments.cv --workdir runs/cv_cpu --collect
    python -m experiments.cv --recipe cornell_sample_cpu --train-seeds 0,1 --workdir runs/cv_seeds
    python -m experiments.cv --pool runs/cv_cpu runs/cv_cpu_seed1 --workdir runs/cv_pooled
    python -m experiments.cv --ensemble runs/cv_seeds/seed0 runs/cv_seeds/seed1 --workdir runs/ens

Default data: the 70 shared Cornell samples (``../shared/data/cornell_sample``), object-wise
folds (the packaged object map; ``--object-map`` for another folder; without a map
``--split object`` is refused). ``--split block`` folds runs of consecutive scene ids, and a
recipe with ``data.more_sources`` (``cornell_full_cpu``) folds each source the same way and
scores each apart:

    python -m experiments.cv --recipe cornell_full_cpu --split block --workdir runs/cv_full
 Re-running the same command skips finished folds and resumes an
interrupted one. ``--fold i`` runs one fold (run several such processes side by side, then
``--collect``); ``--jobs N`` starts N such processes itself. A recipe with ``pretrain.source``
pretrains its encoder once, in ``<workdir>/pretrain``, before the folds, which all start from
it. Writes ``<workdir>/cv.json``, ``cv.md`` and ``cv.png`` (per-fold top-1 / top-k / grid,
mean +- std over folds). ``--train-seeds 0,1`` runs the whole CV once per training seed
(``loop.seed``) in ``<workdir>/seed<S>`` and pools them into ``seeds.json``, ``seeds.md`` and
``seeds.png`` (mean +- std over all fold-runs and the spread between seeds);
``--pool DIR ...`` pools finished CVs that differ only in the seed; ``--ensemble DIR ...``
scores each fold of such CVs by the ensemble of their final parameters (nothing trained; its
own cv.json, cv.md and cv.png in ``--workdir``). Exit status: 0 done,
2 bad arguments or data, 1 a fold failed.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

from graspformer_jax import configs as config_lib
from graspformer_jax.cli import HelpFormatter, positive_count_arg, quiet_libraries
from graspformer_jax.compile_cache import enable_compilation_cache
from graspformer_jax.data.readers.sample import DataError
from graspformer_jax.studies import cv, ensemble
from graspformer_jax.studies import seeds as seed_pools
from graspformer_jax.training.loop import TrainingDiverged


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.cv",
                                description=__doc__.split("\n\n")[0],
                                formatter_class=HelpFormatter)
    p.add_argument("--recipe", default="cornell_sample_cpu", help="recipe to cross-validate")
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="KEY=VALUE",
                   help="config override for every fold (repeatable; default: none)")
    p.add_argument("--folds", type=int, default=5, help="number of folds")
    p.add_argument("--split", choices=("object", "image", "block"), default="object",
                   help="object-wise (no object in train and test), image-wise folds, or "
                        "blocks of consecutive scene ids (the recipe's data.test_fraction "
                        "set apart first; needed for a recipe with data.more_sources)")
    p.add_argument("--seed", type=int, default=0, help="fold-assignment seed")
    p.add_argument("--data", "--src", dest="data", default=None, metavar="DIR",
                   help=f"the Cornell-layout folder to cross-validate (--split block: or a "
                        f"crop folder) (default: {cv.DEFAULT_SOURCE}; --src is the old "
                        "spelling)")
    p.add_argument("--object-map", default=None, metavar="FILE",
                   help="'<image id> <object id>' lines (default: the packaged map)")
    p.add_argument("--workdir", required=True, metavar="DIR",
                   help="the cross-validation's directory: folds, plan and results")
    p.add_argument("--fold", type=int, action="append", default=None, metavar="I",
                   help="run only this fold (repeatable); others are left alone "
                        "(default: every fold)")
    p.add_argument("--jobs", type=int, default=1,
                   help="folds run at once, each in its own process")
    p.add_argument("--collect", action="store_true",
                   help="only aggregate the finished folds of --workdir's plan")
    p.add_argument("--top-k-accuracy", "--k", dest="top_k_accuracy", type=positive_count_arg,
                   default=5,
                   metavar="K",
                   help="K of the reported top-K accuracy: an image counts when one of its K "
                        "best grasps matches (--k is the old spelling)")
    p.add_argument("--variant", action="append", default=[], metavar="V",
                   help="also score the same final checkpoints as: raw (raw parameters of a "
                        "run with an EMA), tta:SPEC, vote:IOU (box voting), or parts joined "
                        "by / (raw/tta:SPEC); reported beside the headline (repeatable; "
                        "added to finished folds without retraining; default: none)")
    p.add_argument("--train-seeds", default=None, metavar="S,S,...",
                   help="run the CV once per training seed (loop.seed), in <workdir>/seed<S>, "
                        "and pool them into <workdir>/seeds.json|md|png (with --collect: only "
                        "pool the finished ones; default: one CV of the recipe's seed)")
    p.add_argument("--pool", nargs="+", default=None, metavar="DIR",
                   help="only pool these finished CVs (workdirs or cv.json files of one recipe "
                        "that differ only in loop.seed) into --workdir/seeds.json|md|png "
                        "(default: none)")
    p.add_argument("--ensemble", nargs="+", default=None, metavar="DIR",
                   help="train nothing: score each fold by the ensemble of these finished CVs' "
                        "final parameters (workdirs of one recipe that differ only in "
                        "loop.seed; head outputs averaged), as a CV in --workdir (default: none)")
    p.add_argument("--tta", default=None, metavar="SPEC",
                   help="test-time augmentation for the held-out scoring (see experiments.eval "
                        "--tta); reported instead of single-pass accuracy, so use its own "
                        "workdir (default: none, one pass)")
    return p


def _plan_from_args(args, overrides=None):
    opts = cv.EvalOptions(k=args.top_k_accuracy, tta=args.tta)
    overrides = args.overrides if overrides is None else overrides
    return cv.make_plan(args.recipe, overrides, src=args.data or cv.DEFAULT_SOURCE,
                        split=args.split, n_folds=args.folds, seed=args.seed,
                        object_map=args.object_map, eval_options=opts)


def _child_argv(argv: list[str], fold: int) -> list[str]:
    """This command for one fold: without --jobs/--fold, with --fold I."""
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
            continue
        if a in ("--jobs", "--fold"):
            skip = True
            continue
        if a.startswith(("--jobs=", "--fold=")):
            continue
        out.append(a)
    return [sys.executable, "-m", "experiments.cv", *out, "--fold", str(fold)]


def run_parallel(plan, workdir: Path, argv: list[str], jobs: int, folds) -> int:
    """Run the pending folds as child processes, ``jobs`` at a time (logs in
    ``<workdir>/fold<i>/log.txt``); returns the number of failed folds."""
    cv.save_or_check_plan(plan, workdir)
    cv.shared_pretraining(plan, workdir, lambda t: print(t, flush=True))  # once, before the folds
    pending = [f for f in folds if cv.fold_status(plan, f, workdir) not in ("done", "running")]
    running: dict[int, subprocess.Popen] = {}
    failed, t0, spent = 0, time.perf_counter(), []
    while pending or running:
        while pending and len(running) < jobs:
            f = pending.pop(0)
            (workdir / f"fold{f}").mkdir(parents=True, exist_ok=True)
            with open(workdir / f"fold{f}" / "log.txt", "a") as log:
                running[f] = subprocess.Popen(_child_argv(argv, f), stdout=log,
                                              stderr=subprocess.STDOUT)
            running[f].started = time.perf_counter()
            print(f"fold {f}: started (pid {running[f].pid}, log {workdir}/fold{f}/log.txt)",
                  flush=True)
        time.sleep(5)
        for f, proc in list(running.items()):
            if proc.poll() is None:
                continue
            del running[f]
            spent.append(time.perf_counter() - proc.started)
            failed += proc.returncode != 0
            summary = cv.collect(plan, workdir)
            print(f"fold {f}: exit {proc.returncode}; "
                  + cv.progress_line(summary["folds_done"], plan.n_folds,
                                     time.perf_counter() - t0, spent, jobs), flush=True)
    return failed


def _announce(plan, workdir: Path) -> None:
    print(f"cv: {plan.n_folds}-fold {plan.split}-wise on {plan.src}, recipe {plan.recipe}, "
          f"workdir {workdir}", flush=True)
    for f in plan.folds:
        print(f"  fold {f.index}: {len(f.test_ids)} test images, objects "
              f"{', '.join(f.test_objects)}", flush=True)


def _run_plan(args, argv: list[str], plan, workdir: Path, folds) -> tuple[dict, int]:
    """Run one plan's folds; returns (summary, failed folds)."""
    _announce(plan, workdir)
    if args.jobs > 1:
        failed = run_parallel(plan, workdir, argv, args.jobs, folds)
        return cv.collect(plan, workdir), failed
    return cv.run_cv(plan, workdir, folds=folds, variants=args.variant,
                     log=lambda t: print(t, flush=True)), 0


def _run_seeds(args, workdir: Path) -> dict:
    """--train-seeds: one CV per training seed in <workdir>/seed<S>; returns the pooled report."""
    seeds = seed_pools.parse_seeds(args.train_seeds)
    if args.jobs > 1 or args.fold is not None:
        raise cv.CVError("--train-seeds runs every fold of every seed in this process; "
                         "drop --jobs / --fold (or run one seed's CV per command)")
    summaries = []
    for i, seed in enumerate(seeds):
        overrides = seed_pools.seed_overrides(args.overrides, seed)
        seed_dir = seed_pools.seed_workdir(workdir, seed)
        print(f"cv: training seed {seed} ({i + 1} of {len(seeds)})", flush=True)
        if args.collect:
            summary = cv.collect(cv.load_plan(seed_dir), seed_dir)
        else:
            summary = _run_plan(args, [], _plan_from_args(args, overrides), seed_dir, None)[0]
        if "accuracy" in summary:
            a = summary["accuracy"]
            print(f"cv: training seed {seed}: top-1 {100 * a['mean']:.1f} ± "
                  f"{100 * a['std']:.1f} % over {summary['folds_done']} folds "
                  f"({seed_dir / cv.CV_MD})", flush=True)
        summaries.append(summary)
    unfinished = [s for s, summary in zip(seeds, summaries, strict=True)
                  if not summary["complete"]]
    if unfinished:
        raise cv.CVError(f"training seeds {unfinished} have unfinished folds; nothing pooled")
    return seed_pools.write_report(summaries, workdir)


def _print_pooled(pooled: dict, workdir: Path) -> int:
    print(seed_pools.format_markdown(pooled), flush=True)
    print(f"results: {workdir / seed_pools.SEEDS_JSON} (also {seed_pools.SEEDS_MD}, "
          f"{seed_pools.SEEDS_PNG})")
    return 0


def _run_folds(args, argv: list[str], workdir: Path) -> tuple[dict, int]:
    """The plain CV of the arguments (``--fold`` / ``--jobs`` as given)."""
    plan = _plan_from_args(args)
    folds = args.fold if args.fold is not None else list(range(plan.n_folds))
    if [f for f in folds if not 0 <= f < plan.n_folds] or args.jobs < 1:
        raise cv.CVError(f"--fold must be in 0..{plan.n_folds - 1} and --jobs >= 1")
    return _run_plan(args, argv, plan, workdir, folds)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    workdir = Path(args.workdir)
    errors = (cv.CVError, config_lib.ConfigError, DataError, FileExistsError,
              FileNotFoundError, ValueError)
    try:
        if args.pool:
            summaries = [seed_pools.load_summary(Path(d)) for d in args.pool]
            return _print_pooled(seed_pools.write_report(summaries, workdir), workdir)
        if args.collect and args.train_seeds is None:
            print(cv.format_markdown(ensemble.collect_workdir(workdir)))
            return 0
        quiet_libraries()
        enable_compilation_cache()
        if args.ensemble:
            summary, failed = ensemble.run_ensemble(
                [Path(d) for d in args.ensemble], workdir, variants=args.variant,
                log=lambda t: print(t, flush=True)), 0
        elif args.train_seeds is not None:
            return _print_pooled(_run_seeds(args, workdir), workdir)
        else:
            summary, failed = _run_folds(args, argv, workdir)
    except errors as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except TrainingDiverged as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    print(cv.format_markdown(summary), flush=True)
    print(f"results: {workdir / cv.CV_JSON} (also {cv.CV_MD}, {cv.CV_PNG})")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
