"""Shared command-line plumbing for the ``data_prep`` CLIs. Exit status of each: 0 done,
2 bad arguments or data (one ``error:`` line naming the file and the problem)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from graspformer_jax.cli import crop_arg
from graspformer_jax.data.prepare import format_report
from graspformer_jax.fileio import atomic_write_json


def base_parser(description: str, *, default_crop: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--src", required=True, type=Path, help="dataset folder")
    p.add_argument("--out", required=True, type=Path, help="output folder (train/ and val/)")
    p.add_argument("--size", type=int, default=224, help="model input size S (default 224)")
    p.add_argument("--rotations", type=int, default=18,
                   help="training rotations k*360/R degrees (default 18: 20 deg steps)")
    p.add_argument("--val-rotations", type=int, default=1, help="validation rotations (1)")
    p.add_argument("--val-fraction", type=float, default=0.2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--fold", type=int, default=None, help="k-fold: validation fold number")
    p.add_argument("--folds", type=int, default=5, help="k-fold: number of folds (5)")
    p.add_argument("--crop", type=crop_arg, default=None,
                   help=f"label-free crop 'x0,y0,side' or centre/pad/full (default {default_crop})")
    p.add_argument("--shard-size", type=int, default=256, help="samples per shard (256)")
    p.add_argument("--strict", action="store_true", help="turn every skip into an error")
    p.add_argument("--rebuild", action="store_true", help="rewrite even if complete")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.add_argument("--report-json", type=Path, default=None, help="also write the report here")
    p.add_argument("--workers", type=int, default=1,
                   help="preparation processes (default 1; the shards are the same bytes)")
    return p


def common_kwargs(args) -> dict:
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
    if args.report_json is not None:
        atomic_write_json(args.report_json, json.loads(json.dumps(report, default=str)))
    return 0
