"""Cornell -> shards: ``python -m data_prep.cornell --src DIR --out DIR [options]``.

Writes ``OUT/train`` (every training image rotated ``--rotations`` times) and ``OUT/val``
(unrotated), after the label-free crop (default 140,60,360) and a resize to ``--size``.
"""

from __future__ import annotations

import sys
from pathlib import Path

from data_prep.common import base_parser, common_kwargs, run
from graspformer_jax.cli import command
from graspformer_jax.data.prepare import prepare_cornell


@command
def main(argv=None) -> int:
    p = base_parser("Cornell grasping dataset -> train/val shard sets",
                    default_crop="140,60,360")
    p.add_argument("--split", choices=("image", "object"), default="image")
    p.add_argument("--object-map", type=Path, default=None,
                   help="file of '<image id> <object id>' lines for --split object")
    args = p.parse_args(argv)
    return run(prepare_cornell, args, split=args.split, object_map=args.object_map,
               **common_kwargs(args))


if __name__ == "__main__":
    sys.exit(main())
