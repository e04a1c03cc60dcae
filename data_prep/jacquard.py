"""Jacquard -> shards: ``python -m data_prep.jacquard --data DIR --out DIR [options]``.

``--split object`` keeps every view of one object on one side.
"""

from __future__ import annotations

import sys

from data_prep.common import base_parser, common_kwargs, run
from graspformer_jax.cli import command
from graspformer_jax.data.prepare import prepare_jacquard


def build_parser():
    p = base_parser("python -m data_prep.jacquard", "Jacquard -> train/val shard sets",
                    default_crop="full")
    p.add_argument("--split", choices=("image", "object"), default="image",
                   help="what the validation split holds out: views, or objects (every view "
                        "of one object folder on one side)")
    return p


@command
def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return run(prepare_jacquard, args, split=args.split, **common_kwargs(args))


if __name__ == "__main__":
    sys.exit(main())
