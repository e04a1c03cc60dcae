"""VMRD -> shards: ``python -m data_prep.vmrd --src DIR --out DIR [options]``.

``--split official`` (default): train = ImageSets/Main/trainval.txt, val = test.txt.
"""

from __future__ import annotations

import sys

from data_prep.common import base_parser, common_kwargs, run
from graspformer_jax.cli import command
from graspformer_jax.data.prepare import prepare_vmrd


@command
def main(argv=None) -> int:
    p = base_parser("VMRD -> train/val shard sets (with object boxes)", default_crop="pad")
    p.add_argument("--split", choices=("official", "image"), default="official")
    p.add_argument("--skip-difficult", action="store_true",
                   help="drop objects marked difficult (and their grasps)")
    args = p.parse_args(argv)
    return run(prepare_vmrd, args, split=args.split,
               include_difficult=not args.skip_difficult, **common_kwargs(args))


if __name__ == "__main__":
    sys.exit(main())
