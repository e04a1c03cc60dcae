"""Sweep training runs over a grid (or a list) of config values, e.g. the loss weights
omega, beta, lambda, gamma (``objective.box_weight``, ``angle_weight``, ``class_weight``,
``conf_weight``) or any other ``--set`` key.

    python -m experiments.sweep --recipe default --workdir runs/sweep_weights \\
        --grid objective.box_weight=0.05,0.1 --grid objective.conf_weight=1,2 \\
        --set loop.epochs=4 --seeds 2
    python -m experiments.sweep --recipe cornell_sample_cpu --workdir runs/sweep_cv \\
        --point "objective.box_weight=0.5" --point "objective.box_weight=0.05" --cv 5
    python -m experiments.sweep --point "objective.box_weight=0.05;objective.angle_weight=0.5" \\
        --point "objective.box_weight=0.1;objective.angle_weight=0.25" --workdir runs/sweep_list

``--grid KEY=V1,V2,...`` takes the cartesian product of all grids (values split at ``|``
instead when one holds a comma, e.g. tuples: ``model.encoder.depths=1,1,1,1|2,2,2,2``);
``--point "K=V;K=V"`` adds one explicit point (grids and points do not mix). Every point is
trained with the same seeds ``--seed .. --seed + --seeds - 1`` (unless ``loop.seed`` is swept);
``--cv K`` cross-validates each point and seed (``experiments.cv``'s protocol) instead of
reading the recipe's own validation split. Re-running the same command skips finished
replicates, resumes an interrupted one and rewrites ``<workdir>/results.csv``, ``results.md`` and
``results.png`` (mean ± std of the final held-out top-1 / top-k per point, unweighted loss
terms, time) after every replicate. ``--data`` is every run's data: shards or a raw folder
(as ``experiments.train --data``), or with ``--cv`` the Cornell folder the folds are drawn
from. Library: ``graspformer_jax.studies.sweep``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from experiments.train import data_overrides
from graspformer_jax import configs as config_lib
from graspformer_jax.cli import HelpFormatter, quiet_libraries
from graspformer_jax.compile_cache import enable_compilation_cache
from graspformer_jax.data.readers.sample import DataError
from graspformer_jax.studies import sweep as sweep_lib
from graspformer_jax.studies.cv import DEFAULT_SOURCE, CVError

DEFAULT_WORKDIR = "runs/sweep"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.sweep", description=__doc__.split("\n\n")[0],
        formatter_class=HelpFormatter)
    parser.add_argument("--recipe", default="default", help="base recipe")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="KEY=VALUE",
                        help="common override for every run (repeatable; default: none)")
    parser.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2",
                        help="values of one key; the grids' cartesian product is run "
                             "(repeatable; default: none)")
    parser.add_argument("--point", action="append", default=[], metavar="'K=V;K=V'",
                        help="one explicit point (repeatable; default: none)")
    parser.add_argument("--data", "--cv-src", dest="data", default=None, metavar="DIR",
                        help="every run's data: shards from data_prep or a raw Cornell / VMRD "
                             "/ Jacquard folder, as experiments.train --data (default: the "
                             f"recipe's own); with --cv the Cornell folder of the folds "
                             f"(default: {DEFAULT_SOURCE}; --cv-src is the old spelling)")
    parser.add_argument("--workdir", "--out", dest="workdir", default=DEFAULT_WORKDIR,
                        metavar="DIR",
                        help="the sweep's directory: its runs and results tables (--out is "
                             "the old spelling)")
    parser.add_argument("--seed", type=int, default=0, help="first seed")
    parser.add_argument("--seeds", type=int, default=1,
                        help="seeds per point, the same for every point")
    parser.add_argument("--cv", type=int, default=None, metavar="K",
                        help="cross-validate every point and seed with K folds (default: "
                             "no CV: the recipe's own validation split)")
    parser.add_argument("--cv-split", choices=("object", "image"), default="object",
                        help="the folds of --cv: object-wise or image-wise")
    parser.add_argument("--dry-run", action="store_true", help="print the plan and exit")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    overrides = list(args.overrides)
    out = Path(args.workdir)
    try:
        if args.seeds < 1 or (args.cv is not None and args.cv < 2):
            raise ValueError("--seeds must be >= 1 and --cv >= 2")
        if args.data is not None and not args.cv:
            overrides += data_overrides(args.data, overrides)
        spec = sweep_lib.SweepSpec(args.recipe, tuple(overrides), args.seed, args.seeds,
                                   args.cv, args.cv_split, args.data if args.cv else None)
        runs = sweep_lib.plan_runs(sweep_lib.parse_grid(args.grid),
                                   [sweep_lib.parse_point(p) for p in args.point])
        for run in runs:
            sweep_lib.run_config(spec, run, args.seed)
    except (config_lib.ConfigError, DataError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"sweep: {len(runs)} points x seeds {spec.seeds()} of recipe {args.recipe} in {out}"
          + (f", {args.cv}-fold {args.cv_split}-wise CV each" if args.cv else ""))
    for run in runs:
        print(f"  {run.dirname()}: {' '.join(run.overrides())}")
    if args.dry_run:
        return 0

    quiet_libraries()
    print(f"compilation cache: {enable_compilation_cache()}", flush=True)
    try:
        sweep_lib.sweep(spec, runs, out, log=lambda text: print(text, flush=True))
    except (config_lib.ConfigError, CVError, DataError, FileExistsError, FileNotFoundError,
            ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
