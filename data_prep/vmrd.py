"""VMRD -> shards: ``python -m data_prep.vmrd --data DIR --out DIR [options]``.

``--split official`` (default): train = ImageSets/Main/trainval.txt, val = test.txt.
``--split image`` / ``--split scene``: a seeded random split (``--val-fraction``, ``--fold``);
``scene`` keeps every image of one scene (``--scene-map``: ``<image id> <scene id>`` lines;
default: one scene per image) on one side. ``--pool trainval`` splits only trainval.txt, so
test.txt stays untouched for the final number.
"""

from __future__ import annotations

import sys

from data_prep.common import base_parser, common_kwargs, run
from graspformer_jax.cli import command
from graspformer_jax.data.prepare import prepare_vmrd


def build_parser():
    p = base_parser("python -m data_prep.vmrd",
                    "VMRD -> train/val shard sets (with object boxes)", default_crop="pad")
    p.add_argument("--split", choices=("official", "image", "scene"), default="official",
                   help="official: train = trainval.txt, val = test.txt; image / scene: a "
                        "seeded random split by image or by scene")
    p.add_argument("--pool", choices=("all", "trainval"), default="all",
                   help="images a random split draws from: all annotated images, or "
                        "trainval.txt only (test.txt stays untouched)")
    p.add_argument("--scene-map", default=None, metavar="FILE",
                   help="--split scene: '<image id> <scene id>' lines (default: one scene "
                        "per image)")
    p.add_argument("--skip-difficult", action="store_true",
                   help="drop objects marked difficult and their grasps (default: keep them)")
    return p


@command
def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return run(prepare_vmrd, args, split=args.split, pool=args.pool, scene_map=args.scene_map,
               include_difficult=not args.skip_difficult, **common_kwargs(args))


if __name__ == "__main__":
    sys.exit(main())
