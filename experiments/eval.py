"""Evaluate a checkpoint (or an exported bundle) on shards or a raw dataset folder.

    python -m experiments.eval --checkpoint runs/default --data runs/default/data
    python -m experiments.eval --checkpoint runs/cornell --data /data/cornell_test --out eval/
    python -m experiments.eval --checkpoint bundle/ --data shards/vmrd --split val

``--data`` is a shard set (``manifest.json``), a folder of shard sets (``--split`` picks one,
default ``val``), or a raw Cornell / VMRD / Jacquard folder (label-free crop, predictions mapped
back to the source image; every image in the folder is evaluated). No test-time augmentation
unless ``--tta`` asks for it (e.g. ``--tta flip,rot90``: 8 views fused by voting, see
``graspformer_jax.evaluation.tta``) or the bundle was exported with one (``--tta none``: one
pass); the report then says so, and its accuracy is a TTA accuracy,
not a single-pass one.

The checkpoint or bundle records its training images' source ids: eval counts the images of
``--data`` among them, warns (an accuracy on training images is not a held-out result) and,
with ``--exclude-train``, drops them; ``report.json`` records the overlap (``train_overlap``)
and the step evaluated (``origin``: step, best/latest, EMA or raw).

Prints a summary and writes ``<out>/report.json`` (accuracy, top-k, the angle x Jaccard grid,
mAPg for VMRD with a multi-class model, per-image results, failures, images/s) and PNGs of the
most confident correct (``best_*``) and failed (``worst_*``) images. With categories it also
prints and writes the per-category AP table (``per_category.json``, ``per_category.md``,
``per_category_ap.png``) and mAPg against the decoding settings (grasps kept per image, a cap
per category or a rank decay, per-category or class-agnostic NMS). Exit status: 0 done,
2 bad arguments, checkpoint, data or config mismatch (one ``error:`` line).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from graspformer_jax.cli import (
    add_vote_iou_argument,
    command,
    crop_arg,
    quiet_libraries,
    rank_decay_arg,
)
from graspformer_jax.evaluation import category_report
from graspformer_jax.evaluation import report as report_lib
from graspformer_jax.evaluation.tta import SPEC_HELP
from graspformer_jax.evaluation.validation import MAPG_KEEP_PER_IMAGE, MAPG_RANK_DECAY
from graspformer_jax.fileio import atomic_write_text
from graspformer_jax.inference.live import open_predictor
from graspformer_jax.inference.predictor import DecodeSettings, describe_origin


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.eval",
                                description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True, metavar="DIR",
                   help="training workdir, its checkpoints/ or a step folder, or an export bundle")
    p.add_argument("--data", required=True, metavar="DIR", help="shards or a raw dataset folder")
    p.add_argument("--split", default="val", help="shard split under --data (default: val)")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="report folder (default: <checkpoint>/eval-<data folder name>)")
    p.add_argument("--which", default="latest", choices=("best", "latest"),
                   help="checkpoint step of a workdir (default: latest; 'best' was chosen on "
                        "the validation split, so report it only on other, held-out data)")
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--k", type=int, default=5, help="top-k accuracy (default: 5)")
    p.add_argument("--score-threshold", type=float, default=0.0)
    p.add_argument("--nms-iou", type=float, default=0.5)
    add_vote_iou_argument(p)
    p.add_argument("--top-k", type=int, default=100, help="candidates per image before NMS")
    p.add_argument("--max-grasps", type=_optional_int, default=MAPG_KEEP_PER_IMAGE,
                   help="grasps kept per image after NMS (default: %(default)s; 'all')")
    p.add_argument("--max-per-class", type=_optional_int, default=None,
                   help="grasps kept per predicted category per image: N or 'all' (default)")
    p.add_argument("--rank-decay", type=_decay, default="auto",
                   help="score each predicted category's r-th grasp x DECAY**r: a number in "
                        "(0, 1], 'none', or 'auto' (default: "
                        f"{MAPG_RANK_DECAY} when the data and the model have categories)")
    p.add_argument("--nms", choices=("per-category", "class-agnostic"), default="per-category",
                   help="NMS among grasps of one predicted category, or among all")
    p.add_argument("--no-sensitivity", action="store_true",
                   help="skip the mAPg-against-decoding-settings table")
    p.add_argument("--crop", type=crop_arg, default=None,
                   help="label-free crop for raw folders: centre, pad, full or x0,y0,side "
                        "(default: the dataset's: Cornell 140,60,360, VMRD pad, Jacquard full)")
    p.add_argument("--tta", default=None, metavar="SPEC",
                   help=f"{SPEC_HELP} (default: a bundle's own, else a single pass)")
    p.add_argument("--exclude-train", action="store_true",
                   help="drop the images that trained the model (by source id, as recorded in "
                        "the checkpoint or bundle)")
    p.add_argument("--limit", type=int, default=None, help="evaluate only the first N images")
    p.add_argument("--pictures", type=int, default=3, help="best and worst PNGs (default: 3)")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    return p


def _optional_int(text: str):
    if text.lower() in ("all", "none"):
        return None
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer or 'all', got {text!r}")
    return value


def _decay(text: str):
    """``--rank-decay``: ``"auto"``, None for ``none``, else a number in (0, 1]."""
    if text.lower() == "auto":
        return "auto"
    return None if text.lower() == "none" else rank_decay_arg(text)


def decode_settings(args, source, predictor) -> DecodeSettings:
    """The decoding settings of the command line; ``--rank-decay auto``: ``MAPG_RANK_DECAY``
    when both the data and the model have categories, else none."""
    decay = args.rank_decay
    if decay == "auto":
        decay = MAPG_RANK_DECAY if source.has_categories and predictor.n_classes > 1 else None
    return DecodeSettings(score_threshold=args.score_threshold, nms_iou=args.nms_iou,
                          max_grasps=args.max_grasps, class_aware=args.nms == "per-category",
                          max_per_class=args.max_per_class, rank_decay=decay,
                          vote_iou=args.vote_iou)


def check_overlap(source, predictor, args):
    """``(source, overlap record)``: warns on stderr about images of ``source`` that trained
    the model and drops them with ``--exclude-train``."""
    overlap = report_lib.training_overlap(source, predictor.train_data.get("source_ids"))
    overlap["excluded"] = False
    if not overlap["checked"]:
        print(f"note: {args.checkpoint} does not record its training images; overlap with "
              f"{args.data} not checked", file=sys.stderr)
    elif overlap["n_images"] and args.exclude_train:
        source = report_lib.without_ids(source, overlap["ids"])
        overlap["excluded"] = True
        print(f"excluded {overlap['n_images']} of {overlap['n_eval_images']} images that "
              f"trained the model; evaluating the other {len(source)}", file=sys.stderr)
    elif overlap["n_images"]:
        print(f"warning: {overlap['n_images']} of {overlap['n_eval_images']} images in "
              f"{args.data} trained this model (e.g. {overlap['ids'][0]}): an accuracy on them "
              "is not a held-out result; --exclude-train drops them", file=sys.stderr)
    return source, overlap


@command
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    quiet_libraries()
    source = report_lib.open_source(args.data, split=args.split, crop=args.crop)
    predictor = open_predictor(args.checkpoint, which=args.which, top_k=args.top_k,
                               tta=args.tta)
    print(f"model: {describe_origin(predictor.origin)} of {args.checkpoint}", file=sys.stderr)
    source, overlap = check_overlap(source, predictor, args)
    settings = predictor.settings = decode_settings(args, source, predictor)
    out = Path(args.out) if args.out else Path(args.checkpoint) / (
        f"eval-{Path(args.data).resolve().name}")
    print(f"evaluating {predictor.description} on {source.layout} {args.data} "
          f"({len(source)} images)", file=sys.stderr)
    result = report_lib.evaluate(predictor, source, batch_size=args.batch_size, k=args.k,
                                 limit=args.limit, progress=not args.quiet,
                                 n_pictures=args.pictures, pictures_dir=out,
                                 class_names=predictor.class_names,
                                 sensitivity=not args.no_sensitivity)
    result = {"checkpoint": str(args.checkpoint), "which": args.which,
              "origin": predictor.origin, "train_overlap": overlap,
              "model": predictor.description, "tta": predictor.tta,
              "settings": {"score_threshold": args.score_threshold, "nms_iou": args.nms_iou,
                           "candidates": args.top_k, "max_grasps": args.max_grasps,
                           "max_per_class": settings.max_per_class,
                           "rank_decay": settings.rank_decay, "nms": args.nms,
                           "vote_iou": settings.vote_iou,
                           "crop": source.crop
                           if hasattr(source, "crop") else "from the shards"}, **result}
    result["category_files"] = category_report.write_category_files(
        result, out, title=f"per-category AP: {Path(args.data).name} ({result['n_images']} "
                           f"images)")
    atomic_write_text(out / "report.json", json.dumps(result, indent=2) + "\n")
    print(report_lib.format_summary(result))
    if predictor.tta:
        print(f"(these accuracies use test-time augmentation {predictor.tta}: not single-pass)")
    print(f"report: {out / 'report.json'}")
    for kind in ("best", "worst"):
        for path in result.get("pictures", {}).get(kind, []):
            print(f"{kind}: {path}")
    for kind, path in result["category_files"].items():
        print(f"per-category {kind}: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
