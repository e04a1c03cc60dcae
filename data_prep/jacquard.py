"""Jacquard -> shards: ``python -m data_prep.jacquard --src DIR --out DIR [options]``.

``--split object`` keeps every view of one object on one side.
"""

from __future__ import annotations

import sys

from data_prep.common import base_parser, common_kwargs, run
from graspformer_jax.cli import command
from graspformer_jax.data.prepare import prepare_jacquard


@command
def main(argv=None) -> int:
    p = base_parser("Jacquard -> train/val shard sets", default_crop="full")
    p.add_argument("--split", choices=("image", "object"), default="image")
    args = p.parse_args(argv)
    return run(prepare_jacquard, args, split=args.split, **common_kwargs(args))


if __name__ == "__main__":
    sys.exit(main())
