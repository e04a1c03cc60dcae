"""Detect grasps in images with a checkpoint or an exported bundle.

    python -m experiments.predict --checkpoint runs/default pcd0100r.png
    python -m experiments.predict --checkpoint bundle/ a.png b.jpg --viz out/ --max-grasps 5

Images are read as RGB (``data.readers.sample.read_rgb``, as ``Predictor.predict`` reads a
path). The latest (final) parameters of a workdir are used unless ``--which best``; the step
is printed on stderr and recorded per image (``checkpoint``: step, best/latest, EMA or raw). A
fixed crop box that does not fit an image, or that was chosen for training images of another
size (e.g. Cornell's 640x480 box on a 1024x1024 Jacquard view), is replaced by the centre crop
with a printed note (recorded as ``crop_note``), or refused with ``--foreign-crop error``.
``--tta flip,rot90`` runs test-time augmentation (a bundle exported with ``--tta`` runs its
own unless ``--tta none``); each entry records it (``tta``).

Prints JSON: per image its path, the label-free crop box ``[x0, y0, side]`` and the grasps
ranked by score, in the image's own pixels: ``x, y`` centre, ``w`` opening, ``h`` jaw size,
``theta_deg`` counter-clockwise on screen in [-90, 90), ``class`` and ``score``. With
``--viz OUT_DIR`` it writes ``<image stem>_grasps.png`` at the image's own resolution: the
ranked grasps (jaw plates thick, opening edges thin; the top-1 orange with a white halo, the
others blue, or every grasp in its predicted category's colour; labels with rank, category
and score outside the rectangles; the crop outlined in white), the graspable-score heatmap
with a colour bar, a zoomed inset around the top-1 grasp and a legend
(``evaluation.pictures.detection_figure``, as in ``experiments.eval``).
Exit status: 0 done, 2 bad arguments, checkpoint or image (one ``error:`` line).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from graspformer_jax import viz
from graspformer_jax.cli import (
    add_vote_iou_argument,
    command,
    crop_arg,
    quiet_libraries,
    rank_decay_arg,
)
from graspformer_jax.data.readers.sample import read_rgb
from graspformer_jax.evaluation.pictures import detection_figure
from graspformer_jax.evaluation.tta import SPEC_HELP
from graspformer_jax.inference.live import open_predictor
from graspformer_jax.inference.predictor import (
    FOREIGN_CROP_POLICIES,
    DecodeSettings,
    describe_origin,
)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.predict",
                                description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True, metavar="DIR",
                   help="training workdir, its checkpoints/ or a step folder, or an export bundle")
    p.add_argument("images", nargs="+", metavar="IMAGE")
    p.add_argument("--viz", default=None, metavar="OUT_DIR", help="write detection PNGs here")
    p.add_argument("--crop", type=crop_arg, default=None,
                   help="centre, pad, full or x0,y0,side (default: the bundle's, or the crop "
                        "the training data was prepared with, else centre)")
    p.add_argument("--max-grasps", type=int, default=5, help="grasps kept per image (5)")
    p.add_argument("--max-per-class", type=int, default=None,
                   help="grasps kept per predicted category (default: no cap)")
    p.add_argument("--rank-decay", type=rank_decay_arg, default=None, metavar="DECAY",
                   help="score each predicted category's r-th grasp x DECAY**r, so each "
                        "category's best grasp comes first (default: off)")
    p.add_argument("--score-threshold", type=float, default=0.0)
    p.add_argument("--tta", default=None, metavar="SPEC",
                   help=f"{SPEC_HELP} (default: a bundle's own, else a single pass)")
    p.add_argument("--nms-iou", type=float, default=0.5)
    add_vote_iou_argument(p)
    p.add_argument("--which", default="latest", choices=("best", "latest"),
                   help="checkpoint step of a workdir (default: latest, the final parameters)")
    p.add_argument("--foreign-crop", default="centre", choices=FOREIGN_CROP_POLICIES,
                   help="a fixed crop that does not suit an image: use the centre crop and "
                        "say so (default), or stop with an error")
    return p


@command
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    quiet_libraries()
    images = [read_rgb(p) for p in args.images]
    settings = DecodeSettings(score_threshold=args.score_threshold, nms_iou=args.nms_iou,
                              max_grasps=args.max_grasps,
                              max_per_class=args.max_per_class, rank_decay=args.rank_decay,
                              vote_iou=args.vote_iou)
    predictor = open_predictor(args.checkpoint, settings=settings, which=args.which,
                               foreign_crop=args.foreign_crop, tta=args.tta)
    print(f"model: {describe_origin(predictor.origin)} of {args.checkpoint}", file=sys.stderr)
    predictor.settings = settings
    results = predictor.predict_arrays(images, crop=args.crop)  # a given --crop: as it is
    out = []
    for path, image, res in zip(args.images, images, results, strict=True):
        entry = {"image": str(path), "crop_box": list(res.crop_box),
                 **({"crop_note": res.crop_note} if res.crop_note else {}),
                 "checkpoint": predictor.origin, "tta": predictor.tta,
                 "grasps": res.records(predictor.class_names)}
        if args.viz:
            png = Path(args.viz) / f"{Path(path).stem}_grasps.png"
            panel = detection_figure(image, res.grasps, heatmap=res.heatmap,
                                     crop_box=res.crop_box, class_names=predictor.class_names,
                                     title=f"{Path(path).name}: {len(res.grasps)} grasps "
                                           f"(crop {list(res.crop_box)})",
                                     top_n=len(res.grasps))
            entry["viz"] = str(viz.save_png(png, panel))
        out.append(entry)
    print(format_predictions(out))
    return 0


def format_predictions(entries: list[dict]) -> str:
    """JSON with one grasp per line (valid JSON, easy to read)."""
    blocks = []
    for e in entries:
        head = json.dumps({k: v for k, v in e.items() if k != "grasps"})[:-1]
        grasps = ",\n".join(f"    {json.dumps(g)}" for g in e["grasps"])
        blocks.append(f'  {head}, "grasps": [\n{grasps}\n  ]}}' if grasps else
                      f'  {head}, "grasps": []}}')
    return "[\n" + ",\n".join(blocks) + "\n]"


if __name__ == "__main__":
    sys.exit(main())
