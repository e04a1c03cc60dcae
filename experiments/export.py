"""Export a checkpoint as a self-contained inference bundle.

    python -m experiments.export --checkpoint runs/default --out bundles/default

Exports the latest (final) parameters unless ``--which best``; prints and records in
``bundle.json`` which step it holds (``origin``: step, best/latest, EMA or raw) and the
training images (``train_data``: source ids and sizes, for ``experiments.eval``'s overlap
check and ``predict``'s crop check).
Writes ``OUT/bundle.json`` (image size, crop, decode defaults, I/O), ``config.json``,
``params.msgpack`` (one portable file), ``params_orbax/`` and ``inference.jaxexport``: a
serialized ``jax.export`` of ``f(params, images (B, S, S, 3) uint8) -> top-K candidate grasps and
the graspable-score heatmap`` (B symbolic where the export allows it, lowered for CPU and CUDA
where possible). The export is run once against the live model and the largest difference is
printed and stored. Load it with ``graspformer_jax.inference.load(OUT)``. ``--tta flip,rot90``
records a test-time augmentation that loading applies (``load(OUT, tta="none")``: one pass).
Exit status: 0 done, 2 bad arguments or checkpoint (one ``error:`` line), 3 the export does not
reproduce the model.
"""

from __future__ import annotations

import argparse
import json
import sys

from graspformer_jax.cli import (
    add_vote_iou_argument,
    command,
    crop_arg,
    quiet_libraries,
    rank_decay_arg,
)
from graspformer_jax.errors import EXIT_NOT_REPRODUCED
from graspformer_jax.evaluation.tta import SPEC_HELP
from graspformer_jax.inference.export import export_bundle
from graspformer_jax.inference.live import training_crop
from graspformer_jax.inference.predictor import DecodeSettings, describe_origin
from graspformer_jax.training.checkpoints import open_for_inference


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.export",
                                description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True, metavar="DIR",
                   help="training workdir, its checkpoints/ or a step folder")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--which", default="latest", choices=("best", "latest"),
                   help="checkpoint step of a workdir (default: latest, the final parameters; "
                        "'best' was chosen on the validation split)")
    p.add_argument("--top-k", type=int, default=100, help="candidates per image (default: 100)")
    p.add_argument("--crop", type=crop_arg, default=None,
                   help="crop policy stored in the bundle (default: the training data's, else "
                   "centre)")
    p.add_argument("--max-grasps", type=int, default=10, help="decode default stored")
    p.add_argument("--max-per-class", type=int, default=None,
                   help="grasps kept per predicted category, stored (default: no cap)")
    p.add_argument("--rank-decay", type=rank_decay_arg, default=None, metavar="DECAY",
                   help="each predicted category's r-th grasp scored x DECAY**r, stored "
                        "(default: off)")
    p.add_argument("--score-threshold", type=float, default=0.0)
    p.add_argument("--nms-iou", type=float, default=0.5)
    add_vote_iou_argument(p, "; stored")
    p.add_argument("--tta", default=None, metavar="SPEC",
                   help=f"{SPEC_HELP}; recorded in bundle.json and applied when the bundle is "
                        "loaded (default: none)")
    p.add_argument("--fixed-batch", action="store_true", help="export for batch 1 only")
    p.add_argument("--force", action="store_true", help="replace an existing OUT")
    return p


@command
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    quiet_libraries()
    found = open_for_inference(args.checkpoint, which=args.which)
    print(f"exporting {describe_origin(found.origin)} of {args.checkpoint}", file=sys.stderr)
    cfg = found.cfg
    crop = args.crop or training_crop(cfg, args.checkpoint) or "centre"
    settings = DecodeSettings(score_threshold=args.score_threshold, nms_iou=args.nms_iou,
                              max_grasps=args.max_grasps, max_per_class=args.max_per_class,
                              rank_decay=args.rank_decay, vote_iou=args.vote_iou)
    meta = export_bundle(cfg, found.params, args.out, top_k=args.top_k, crop=crop,
                         settings=settings, symbolic_batch=not args.fixed_batch,
                         source=str(args.checkpoint), origin=found.origin,
                         train_data=found.train_data, tta=args.tta, overwrite=args.force)
    diff = meta["verification"]["max_abs_diff"]
    print(json.dumps({"out": args.out, "step": meta["step"], "origin": found.origin,
                      "image_size": meta["image_size"], "tta": meta["tta"],
                      "crop": meta["crop"], "symbolic_batch": meta["symbolic_batch"],
                      "platforms": meta["platforms"], "max_abs_diff_vs_live": diff}, indent=1))
    if max(diff.values()) > 1e-4:
        print("error: the exported function does not reproduce the live model", file=sys.stderr)
        return EXIT_NOT_REPRODUCED
    return 0


if __name__ == "__main__":
    sys.exit(main())
