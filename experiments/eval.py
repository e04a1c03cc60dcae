"""Evaluate a shipped model, a checkpoint or an exported bundle on shards or a raw dataset folder.

    python -m experiments.eval --model cornell --data ../shared/data/cornell_sample
    python -m experiments.eval --model scenes --data ../shared/data/jacquard_scenes
    python -m experiments.eval --checkpoint runs/default --data runs/default/data
    python -m experiments.eval --checkpoint runs/cornell --data /data/cornell_test --out eval/
    python -m experiments.eval --checkpoint bundle/ --data shards/vmrd --split val

Without ``--checkpoint`` the shipped ``cornell`` model is scored (``--model NAME``: another);
the decoding settings are the model's own (a bundle stores them) unless a flag changes one.
``--data`` is a shard set (``manifest.json``), a folder of shard sets (``--split`` picks one,
default ``val``), or a raw Cornell / VMRD / Jacquard folder (label-free crop, predictions mapped
back to the source image; every image in the folder is evaluated). No test-time augmentation
unless ``--tta`` asks for it (e.g. ``--tta flip,rot90``: 8 views fused by voting, see
``graspformer_jax.inference.tta``) or the bundle was exported with one (``--tta none``: one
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
import dataclasses
import json
import shlex
import sys
from pathlib import Path

from graspformer_jax.cli import (
    command,
    count_arg,
    crop_arg,
    decode_value,
    positive_count_arg,
    quiet_libraries,
    rank_decay_arg,
)
from graspformer_jax.evaluation import category_report
from graspformer_jax.evaluation import report as report_lib
from graspformer_jax.evaluation.decode import DecodeSettings
from graspformer_jax.evaluation.validation import MAPG_RANK_DECAY
from graspformer_jax.fileio import atomic_write_text
from graspformer_jax.inference.options import (
    add_filter_arguments,
    add_keep_arguments,
    add_model_arguments,
    model_line,
    open_cli_model,
)
from graspformer_jax.inference.tta import SPEC_HELP


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.eval",
                                description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_model_arguments(p)
    p.add_argument("--data", required=True, metavar="DIR",
                   help="shards or a raw dataset folder (required)")
    p.add_argument("--split", default="val", help="shard split under --data (default: val)")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="report folder (default: <checkpoint>/eval-<data folder name>; for a "
                        "shipped model eval/<model>-<data folder name>)")
    p.add_argument("--batch-size", type=positive_count_arg, default=8,
                   help="images per model call (default: %(default)s)")
    p.add_argument("--top-k-accuracy", "--k", dest="top_k_accuracy", type=positive_count_arg,
                   default=5, metavar="K",
                   help="top-K accuracy: correct when any of the K best grasps is (default: "
                        "%(default)s; --k is the old spelling)")
    p.add_argument("--candidates", "--top-k", dest="candidates", type=positive_count_arg,
                   default=100, metavar="N",
                   help="candidate grasps per image before NMS, for a checkpoint (a bundle's "
                        "is fixed at export) (default: %(default)s; --top-k is the old "
                        "spelling)")
    add_filter_arguments(p)
    add_keep_arguments(p)
    p.add_argument("--rank-decay", type=rank_decay_arg, default=None, metavar="DECAY",
                   help="score each predicted category's r-th grasp x DECAY**r: a number in "
                        "(0, 1] or 'none' (default: the model's, else "
                        f"{MAPG_RANK_DECAY} when the data and the model have categories)")
    p.add_argument("--nms", choices=("per-category", "class-agnostic"), default=None,
                   help="NMS among grasps of one predicted category, or among all (default: "
                        "the model's; per-category)")
    p.add_argument("--no-sensitivity", action="store_true",
                   help="skip the mAPg-against-decoding-settings table (default: written)")
    p.add_argument("--crop", type=crop_arg, default=None,
                   help="label-free crop for raw folders: centre, pad, full or x0,y0,side "
                        "(default: the dataset's: Cornell the model's own box, else "
                        "140,60,360; VMRD pad; Jacquard and crop folders full)")
    p.add_argument("--tta", default=None, metavar="SPEC",
                   help=f"{SPEC_HELP} (default: a bundle's own, else a single pass)")
    p.add_argument("--exclude-train", action="store_true",
                   help="drop the images that trained the model (by source id, as recorded in "
                        "the checkpoint or bundle) (default: keep them, with a warning)")
    p.add_argument("--limit", type=positive_count_arg, default=None,
                   help="evaluate only the first N images (default: all)")
    p.add_argument("--pictures", type=count_arg, default=3,
                   help="best and worst PNGs each (default: %(default)s)")
    p.add_argument("--quiet", action="store_true", help="no progress line (default: shown)")
    return p


def decode_settings(args, source, predictor) -> DecodeSettings:
    """The model's decoding settings with the command line's changes; without
    ``--rank-decay``: the model's when it stores one, else ``MAPG_RANK_DECAY`` when both the
    data and the model have categories, else none."""
    base = predictor.settings
    decay = decode_value(args.rank_decay)
    if args.rank_decay is None:
        decay = base.rank_decay
        if decay is None and source.has_categories and predictor.n_classes > 1:
            decay = MAPG_RANK_DECAY
    given = {"score_threshold": args.score_threshold, "nms_iou": args.nms_iou,
             "vote_iou": args.vote_iou, "max_grasps": args.max_grasps,
             "max_per_class": args.max_per_class,
             "class_aware": None if args.nms is None else args.nms == "per-category"}
    changes = {k: decode_value(v) for k, v in given.items() if v is not None}
    return dataclasses.replace(base, rank_decay=decay, **changes)


def model_crop(source, predictor, args) -> None:
    """Without ``--crop``, a raw Cornell folder is cropped as the model's training frames
    were (the bundle's or checkpoint's fixed box), not by the layout's default box: a model
    trained on another crop is scored at the scale it learned."""
    crop = getattr(predictor, "crop", None)
    if args.crop is None and getattr(source, "layout", None) == "cornell" and isinstance(
            crop, (tuple, list)) and tuple(crop) != tuple(source.crop):
        source.crop = tuple(int(v) for v in crop)
        print(f"note: cropping the Cornell frames with the model's own box {list(crop)}",
              file=sys.stderr)


def check_overlap(source, predictor, args, where):
    """``(source, overlap record)``: drops the images of ``source`` that trained the model
    with ``--exclude-train`` (the warning about those kept comes with the summary, counted
    over the images evaluated: :func:`recount_overlap`)."""
    overlap = report_lib.training_overlap(source, predictor.train_data.get("source_ids"))
    overlap["excluded"] = False
    if not overlap["checked"]:
        print(f"note: {where} does not record its training images; overlap with "
              f"{args.data} not checked", file=sys.stderr)
    elif overlap["n_images"] and args.exclude_train:
        source = report_lib.without_ids(source, overlap["ids"])
        overlap["excluded"] = True
        print(f"excluded {overlap['n_images']} of {overlap['n_eval_images']} images that "
              f"trained the model; evaluating the other {len(source)}", file=sys.stderr)
    return source, overlap


def recount_overlap(overlap: dict, evaluated_ids) -> dict:
    """``overlap`` counted over the images actually evaluated (a skipped image, unreadable,
    or one past ``--limit``, is not among them)."""
    if not overlap["checked"] or overlap["excluded"]:
        return overlap
    evaluated = set(evaluated_ids)
    ids = [i for i in overlap["ids"] if i in evaluated]
    return {**overlap, "n_images": len(ids), "n_eval_images": len(evaluated), "ids": ids}


def default_out(args, where: str) -> Path:
    """``--out``'s default: beside the checkpoint, or ``eval/<model>-<data>`` for a shipped
    model (never inside the package)."""
    data_name = Path(args.data).resolve().name
    if args.checkpoint is None:
        return Path("eval") / f"{where}-{data_name}"
    return Path(args.checkpoint) / f"eval-{data_name}"


@command
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    quiet_libraries()
    source = report_lib.open_source(args.data, split=args.split, crop=args.crop)
    predictor, where = open_cli_model(args.checkpoint, args.model, which=args.which,
                                      runtime=args.runtime, top_k=args.candidates, tta=args.tta)
    print(model_line(predictor, where), file=sys.stderr)
    model_crop(source, predictor, args)
    source, overlap = check_overlap(source, predictor, args, where)
    settings = predictor.settings = decode_settings(args, source, predictor)
    out = Path(args.out) if args.out else default_out(args, where)
    print(f"evaluating {predictor.description} on {source.layout} {args.data} "
          f"({len(source)} images)", file=sys.stderr)
    result = report_lib.evaluate(predictor, source, batch_size=args.batch_size,
                                 k=args.top_k_accuracy, limit=args.limit, progress=not args.quiet,
                                 n_pictures=args.pictures, pictures_dir=out,
                                 class_names=predictor.class_names,
                                 sensitivity=not args.no_sensitivity)
    overlap = recount_overlap(overlap, [r["id"] for r in result["per_image"]])
    if overlap["checked"] and overlap["n_images"] and not overlap["excluded"]:
        print(f"warning: {overlap['n_images']} of {overlap['n_eval_images']} images in "
              f"{args.data} trained this model (e.g. {overlap['ids'][0]}): an accuracy on them "
              "is not a held-out result; --exclude-train drops them", file=sys.stderr)
    result = {"checkpoint": str(where), "which": args.which, "data": str(args.data),
              "command": shlex.join(["python", "-m", "experiments.eval",
                                     *(sys.argv[1:] if argv is None else argv)]),
              "origin": predictor.origin, "train_overlap": overlap,
              "model": predictor.description,
              "record": getattr(predictor, "record", None) or None,  # a checkpoint's TTA: none
              "tta": predictor.tta,
              "settings": {**settings.select_kwargs(), "candidates": args.candidates,
                           "nms": "per-category" if settings.class_aware else
                           "class-agnostic",
                           "crop": source.crop
                           if hasattr(source, "crop") else "from the shards"}, **result}
    result["category_files"] = category_report.write_category_files(
        result, out, title=f"per-category AP: {Path(args.data).name} ({result['n_images']} "
                           f"images)")
    atomic_write_text(out / "report.json", json.dumps(result, indent=2) + "\n")
    print_summary(result, predictor, out)
    return 0


def print_summary(result: dict, predictor, out: Path) -> None:
    """The console summary, each skipped image with its reason, and the files written."""
    print(report_lib.format_summary(result))
    for skip in result["skipped"]:
        print(f"skipped {skip['id']}: {skip['reason']}")
    if predictor.tta:
        print(f"(these accuracies use test-time augmentation {predictor.tta}: not single-pass)")
    print(f"report: {out / 'report.json'}")
    for kind in ("best", "worst"):
        for path in result.get("pictures", {}).get(kind, []):
            print(f"{kind}: {path}")
    for kind, path in result["category_files"].items():
        print(f"per-category {kind}: {path}")


if __name__ == "__main__":
    sys.exit(main())
