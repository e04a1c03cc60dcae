"""Evaluate a checkpoint (or an exported bundle) on shards or a raw dataset folder.

    python -m experiments.eval --checkpoint runs/default --data runs/default/data
    python -m experiments.eval --checkpoint runs/cornell --data /data/cornell_test --out eval/
    python -m experiments.eval --checkpoint bundle/ --data shards/vmrd --split val

``--data`` is a shard set (``manifest.json``), a folder of shard sets (``--split`` picks one,
default ``val``), or a raw Cornell / VMRD / Jacquard folder (label-free crop, predictions mapped
back to the source image; every image in the folder is evaluated). No test-time augmentation
unless ``--tta`` asks for it (e.g. ``--tta flip,rot90``: 8 views fused by voting, see
``graspformer_jax.evaluation.tta``); the report then says so, and its accuracy is a TTA accuracy,
not a single-pass one.

Prints a summary and writes ``<out>/report.json`` (accuracy, top-k, the angle x Jaccard grid,
mAPg for VMRD with a multi-class model, per-image results, failures, images/s) and PNGs of the
most confident correct (``best_*``) and failed (``worst_*``) images. Exit status: 0 done,
2 bad arguments, checkpoint, data or config mismatch.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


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
    p.add_argument("--top-k", type=int, default=100, help="candidates per image before NMS")
    p.add_argument("--crop", default=None,
                   help="label-free crop for raw folders: centre, pad, full or x0,y0,side "
                        "(default: the dataset's: Cornell 140,60,360, VMRD pad, Jacquard full)")
    p.add_argument("--tta", default=None, metavar="SPEC",
                   help="test-time augmentation: view groups flip, vflip, rot90, rotN (comma: "
                        "their product) and options +max, +mean (default: none, single pass)")
    p.add_argument("--limit", type=int, default=None, help="evaluate only the first N images")
    p.add_argument("--pictures", type=int, default=3, help="best and worst PNGs (default: 3)")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    return p


def quiet_libraries() -> None:
    """Hide orbax/absl's informational warnings (read-only checkpoint managers)."""
    import logging

    logging.getLogger("absl").setLevel(logging.ERROR)


def parse_crop(text):
    if text is None or "," not in text:
        return text
    try:
        return tuple(int(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"--crop {text!r}: expected centre, pad, full or x0,y0,side") from None


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    quiet_libraries()
    from graspformer_jax import config as config_lib
    from graspformer_jax import inference
    from graspformer_jax.datasets.sample import DataError
    from graspformer_jax.evaluation import report as report_lib

    try:
        crop = parse_crop(args.crop)
        source = report_lib.open_source(args.data, split=args.split, crop=crop)
        settings = inference.DecodeSettings(score_threshold=args.score_threshold,
                                            nms_iou=args.nms_iou, max_grasps=None)
        predictor = inference.open_predictor(args.checkpoint, settings=settings,
                                             which=args.which, top_k=args.top_k)
        predictor.settings = settings
        if args.tta:
            from graspformer_jax.evaluation.tta import with_tta

            predictor = with_tta(predictor, args.tta)
        out = Path(args.out) if args.out else Path(args.checkpoint) / (
            f"eval-{Path(args.data).resolve().name}")
        print(f"evaluating {predictor.description} on {source.layout} {args.data} "
              f"({len(source)} images)", file=sys.stderr)
        result = report_lib.evaluate(predictor, source, batch_size=args.batch_size, k=args.k,
                                     limit=args.limit, progress=not args.quiet,
                                     n_pictures=args.pictures, pictures_dir=out,
                                     class_names=predictor.class_names)
    except (inference.InferenceError, report_lib.SourceError, DataError, ValueError,
            config_lib.ConfigError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    result = {"checkpoint": str(args.checkpoint), "which": args.which,
              "model": predictor.description, "tta": args.tta,
              "settings": {"score_threshold": args.score_threshold, "nms_iou": args.nms_iou,
                           "candidates": args.top_k, "crop": source.crop
                           if hasattr(source, "crop") else "from the shards"}, **result}
    config_lib.atomic_write_text(out / "report.json", json.dumps(result, indent=2) + "\n")
    print(report_lib.format_summary(result))
    if args.tta:
        print(f"(these accuracies use test-time augmentation {args.tta}: not single-pass)")
    print(f"report: {out / 'report.json'}")
    for kind in ("best", "worst"):
        for path in result.get("pictures", {}).get(kind, []):
            print(f"{kind}: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
