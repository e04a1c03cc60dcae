"""Crop folders in the grasp_multiObject_multiGrasp layout -> shards:
``python -m data_prep.multigrasp --data DIR --out DIR [options]``.

``DIR`` holds ``Images/``, ``Annotations/*.txt`` (``cls xmin ymin xmax ymax`` lines) and
optionally ``ImageSets/train.txt`` (e.g. ``shared/data/cornell_crops``). Every crop of a scene
(``pcd0201r_preprocessed_1`` and ``_2``: scene ``pcd0201``) stays on one side of each split.
"""

from __future__ import annotations

import sys

from data_prep.common import add_test_fraction, base_parser, common_kwargs, run
from graspformer_jax.cli import command
from graspformer_jax.data.prepare import prepare_multigrasp


def build_parser():
    p = base_parser("python -m data_prep.multigrasp",
                    "grasp_multiObject_multiGrasp crop folder -> train/val shard sets",
                    default_crop="full")
    p.add_argument("--split", choices=("block", "scene", "image"), default="block",
                   help="what the validation split holds out: blocks of consecutive scene "
                        "ids, whole scenes at random, or crops at random (a scene's crops "
                        "may then straddle)")
    add_test_fraction(p)
    return p


@command
def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return run(prepare_multigrasp, args, split=args.split, test_fraction=args.test_fraction,
               **common_kwargs(args))


if __name__ == "__main__":
    sys.exit(main())
