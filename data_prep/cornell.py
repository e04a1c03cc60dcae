"""Cornell -> shards: ``python -m data_prep.cornell --data DIR --out DIR [options]``.

Writes ``OUT/train`` (every training image rotated ``--rotations`` times) and ``OUT/val``
(unrotated), after the label-free crop (default 140,60,360) and a resize to ``--size``; with
``--split block --test-fraction F`` also ``OUT/test``, the last images by number.
"""

from __future__ import annotations

import sys
from pathlib import Path

from data_prep.common import add_test_fraction, base_parser, common_kwargs, run
from graspformer_jax.cli import command
from graspformer_jax.data.prepare import prepare_cornell


def build_parser():
    p = base_parser("python -m data_prep.cornell",
                    "Cornell grasping dataset -> train/val shard sets",
                    default_crop="140,60,360")
    p.add_argument("--split", choices=("image", "object", "block"), default="image",
                   help="what the validation split holds out: images, objects (every "
                        "image of one object on one side) or blocks of consecutive image "
                        "numbers")
    add_test_fraction(p)
    p.add_argument("--object-map", type=Path, default=None, metavar="FILE",
                   help="--split object: '<image id> <object id>' lines (default: runs of "
                        "consecutive image ids taken as one object)")
    return p


@command
def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return run(prepare_cornell, args, split=args.split, object_map=args.object_map,
               test_fraction=args.test_fraction, **common_kwargs(args))


if __name__ == "__main__":
    sys.exit(main())
