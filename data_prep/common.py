"""Shared command-line plumbing for the ``data_prep`` CLIs. Exit status of each: 0 done,
2 bad arguments or data (one ``error:`` line naming the file and the problem)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from graspformer_jax.cli import HelpFormatter, crop_arg, positive_count_arg
from graspformer_jax.data.prepare import format_report
from graspformer_jax.errors import ConfigError
from graspformer_jax.fileio import atomic_write_json


def base_parser(prog: str, description: str, *, default_crop: str) -> argparse.ArgumentParser:
    """The options every ``data_prep`` CLI shares; ``prog`` is its usage name
    (``python -m data_prep.cornell``)."""
    p = argparse.ArgumentParser(prog=prog, description=description,
                                formatter_class=HelpFormatter)
    p.add_argument("--data", "--src", dest="src", required=True, type=Path, metavar="DIR",
                   help="the raw dataset folder (required; --src is the old spelling)")
    p.add_argument("--out", required=True, type=Path, metavar="DIR",
                   help="output folder: writes DIR/train and DIR/val shard sets (required)")
    p.add_argument("--size", type=positive_count_arg, default=224,
                   help="model input size S in pixels")
    p.add_argument("--rotations", type=positive_count_arg, default=18,
                   help="training rotations, k*360/R degrees each (18: 20 deg steps)")
    p.add_argument("--val-rotations", type=positive_count_arg, default=1,
                   help="validation rotations (1: unrotated)")
    p.add_argument("--val-fraction", type=float, default=0.2,
                   help="fraction of the images (or objects, scenes) held out for validation "
                        "by a random split")
    p.add_argument("--seed", type=int, default=0, help="seed of the random split")
    p.add_argument("--fold", type=int, default=None,
                   help="k-fold: the validation fold number, 0..folds-1 (default: no k-fold, "
                        "a --val-fraction split)")
    p.add_argument("--folds", type=int, default=5, help="k-fold: the number of folds")
    p.add_argument("--crop", type=crop_arg, default=None,
                   help=f"label-free crop 'x0,y0,side' or centre/pad/full "
                        f"(default: {default_crop})")
    p.add_argument("--shard-size", type=positive_count_arg, default=256,
                   help="samples per shard file")
    p.add_argument("--strict", action="store_true",
                   help="turn every skip (NaN rectangle, malformed label file, missing image) "
                        "into an error (default: skip and count)")
    p.add_argument("--rebuild", action="store_true",
                   help="rewrite the shards even if they are complete (default: keep them)")
    p.add_argument("--quiet", action="store_true",
                   help="no progress line (default: a progress line with rate and ETA)")
    p.add_argument("--report-json", type=Path, default=None, metavar="FILE",
                   help="also write the closing report as JSON here (default: not written)")
    p.add_argument("--workers", type=positive_count_arg, default=1,
                   help="preparation processes (the shards are the same bytes)")
    return p


def add_test_fraction(p: argparse.ArgumentParser) -> None:
    """``--test-fraction``, for the layouts that set a test set apart by scene id."""
    p.add_argument("--test-fraction", type=float, default=0.0,
                   help="--split block: the last fraction of the scenes by id is written "
                        "to OUT/test and neither trains nor validates")


def check_split_args(args) -> None:
    """The split flags that argparse cannot check alone; ConfigError (one ``error:`` line)."""
    if args.fold is not None and not (args.folds >= 2 and 0 <= args.fold < args.folds):
        raise ConfigError(f"--fold {args.fold} of --folds {args.folds}: need --folds >= 2 and "
                          f"--fold in 0..folds-1")
    if not 0.0 <= args.val_fraction < 1.0:
        raise ConfigError(f"--val-fraction must be in [0, 1), got {args.val_fraction}")
    if not 0.0 <= getattr(args, "test_fraction", 0.0) < 1.0:
        raise ConfigError(f"--test-fraction must be in [0, 1), got {args.test_fraction}")


def common_kwargs(args) -> dict:
    check_split_args(args)
    kwargs = dict(size=args.size, rotations=args.rotations, val_rotations=args.val_rotations,
                  val_fraction=args.val_fraction, seed=args.seed, fold=args.fold,
                  folds=args.folds, shard_size=args.shard_size, strict=args.strict,
                  rebuild=args.rebuild, progress=not args.quiet, workers=args.workers)
    if args.crop is not None:
        kwargs["crop"] = args.crop
    return kwargs


def run(prepare, args, **kwargs) -> int:
    """Call ``prepare(src, out, **kwargs)`` and print the closing report (each CLI's ``main`` is
    wrapped in ``cli.command``, which turns expected errors into one line and exit code 2)."""
    report = prepare(args.src, args.out, **kwargs)
    print(format_report(report))
    for line in empty_split_warnings(report):
        print(line, file=sys.stderr)
    if args.report_json is not None:
        atomic_write_json(args.report_json, json.loads(json.dumps(report, default=str)))
    return 0


def empty_split_warnings(report: dict) -> list[str]:
    """One ``warning:`` line for each split that was asked for but holds no sample (every
    image of it skipped, or dropped for want of a grasp): a run trained on the folder would
    have nothing there. A split that was not asked for (``none``) is no warning."""
    lines = []
    for name, split in report["splits"].items():
        if split is None or split["num_samples"] > 0:
            continue
        reader = split["reader"]
        why = ", ".join(f"{k} {v}" for k, v in sorted(reader["skipped_images"].items()))
        dropped = split.get("samples_dropped_no_grasp", 0)
        lines.append(
            f"warning: {Path(report['out']) / name}: 0 samples: of {report.get('src', '?')}'s "
            f"{reader['images_read']} {name} image(s), {reader['images_kept']} kept"
            + (f" (skipped: {why})" if why else "")
            + (f", {dropped} dropped with no grasp left in the crop" if dropped else "")
            + f"; a run trained on {report['out']} has no {name} data: fix the files named "
              "above, or run with --strict to stop at the first")
    return lines
