"""Sweep training runs over a grid (or a list) of config values, e.g. the loss weights
omega, beta, lambda, gamma (``objective.box_weight``, ``angle_weight``, ``class_weight``,
``conf_weight``) or any other ``--set`` key.

    python -m experiments.sweep --recipe default --out runs/sweep_weights \\
        --grid objective.box_weight=0.05,0.1 --grid objective.conf_weight=1,2 \\
        --set loop.epochs=4 --seeds 2
    python -m experiments.sweep --recipe cornell_sample_cpu --out runs/sweep_cv \\
        --point "objective.box_weight=0.5" --point "objective.box_weight=0.05" --cv 5
    python -m experiments.sweep --point "objective.box_weight=0.05;objective.angle_weight=0.5" \\
        --point "objective.box_weight=0.1;objective.angle_weight=0.25" --out runs/sweep_list

``--grid KEY=V1,V2,...`` takes the cartesian product of all grids (values split at ``|``
instead when one holds a comma, e.g. tuples: ``model.encoder.depths=1,1,1,1|2,2,2,2``);
``--point "K=V;K=V"`` adds one explicit point (grids and points do not mix). Every point is
trained with the same seeds ``--seed .. --seed + --seeds - 1`` (unless ``loop.seed`` is swept);
``--cv K`` cross-validates each point and seed (``experiments.cv``'s protocol) instead of
reading the recipe's own validation split. Re-running the same command skips finished
replicates, resumes an interrupted one and rewrites ``<out>/results.csv``, ``results.md`` and
``results.png`` (mean ± std of the final held-out top-1 / top-k per point, unweighted loss
terms, time) after every replicate. Library: ``graspformer_jax.training.sweep``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from graspformer_jax import configs as config_lib
from graspformer_jax.cli import quiet_libraries
from graspformer_jax.training import sweep as sweep_lib


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.sweep", description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--recipe", default="default", help="base recipe (default: default)")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="KEY=VALUE", help="common override for every run (repeatable)")
    parser.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2",
                        help="values of one key; the grids' cartesian product is run")
    parser.add_argument("--point", action="append", default=[], metavar="'K=V;K=V'",
                        help="one explicit point (repeatable)")
    parser.add_argument("--data", default=None, metavar="DIR",
                        help="shards for every run (sets data.shards; not with --cv)")
    parser.add_argument("--out", default=None, help="sweep directory (default: runs/sweep)")
    parser.add_argument("--seed", type=int, default=0, help="first seed (default: 0)")
    parser.add_argument("--seeds", type=int, default=1,
                        help="seeds per point, the same for every point (default: 1)")
    parser.add_argument("--cv", type=int, default=None, metavar="K",
                        help="cross-validate every point and seed with K folds")
    parser.add_argument("--cv-split", choices=("object", "image"), default="object")
    parser.add_argument("--cv-src", default=None, metavar="DIR",
                        help="Cornell folder for --cv (default: ../shared/data/cornell_sample)")
    parser.add_argument("--dry-run", action="store_true", help="print the plan and exit")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    overrides = list(args.overrides)
    if args.data is not None:
        overrides.append(f"data.shards={args.data}")
    out = Path(args.out or "runs/sweep")
    try:
        if args.seeds < 1 or (args.cv is not None and args.cv < 2):
            raise ValueError("--seeds must be >= 1 and --cv >= 2")
        if args.cv and args.data:
            raise ValueError("--cv prepares each fold from the raw folder; drop --data")
        spec = sweep_lib.SweepSpec(args.recipe, tuple(overrides), args.seed, args.seeds,
                                   args.cv, args.cv_split, args.cv_src)
        runs = sweep_lib.plan_runs(sweep_lib.parse_grid(args.grid),
                                   [sweep_lib.parse_point(p) for p in args.point])
        for run in runs:
            sweep_lib.run_config(spec, run, args.seed)
    except (config_lib.ConfigError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"sweep: {len(runs)} points x seeds {spec.seeds()} of recipe {args.recipe} in {out}"
          + (f", {args.cv}-fold {args.cv_split}-wise CV each" if args.cv else ""))
    for run in runs:
        print(f"  {run.dirname()}: {' '.join(run.overrides())}")
    if args.dry_run:
        return 0

    from graspformer_jax.training import loop
    from graspformer_jax.training.cv import CVError

    quiet_libraries()
    print(f"compilation cache: {loop.enable_compilation_cache()}", flush=True)
    try:
        sweep_lib.sweep(spec, runs, out, log=lambda text: print(text, flush=True))
    except (config_lib.ConfigError, CVError, FileExistsError, FileNotFoundError,
            ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
