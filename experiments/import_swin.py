"""Import an official Swin checkpoint for training with ``--init-from DIR``.

    python -m experiments.import_swin --checkpoint swin_tiny_patch4_window7_224.pth \\
        --config swin_t --out runs/pretrained/swin_t

Reads the microsoft/Swin-Transformer layout or timm's (auto-detected; ``--layout`` forces one)
from ``.pth`` (needs torch), ``.safetensors`` or ``.npz``; writes ``DIR/encoder_params.npz`` and
``DIR/encoder_meta.json``. The detection backbone's per-stage output norms are not in
classification checkpoints and start fresh.
"""

from __future__ import annotations

import argparse
import sys

from graspformer_jax.cli import HelpFormatter, command
from graspformer_jax.configs import swin_config
from graspformer_jax.models.import_weights import import_checkpoint


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m experiments.import_swin",
                                 description=__doc__.split("\n\n")[0],
                                 formatter_class=HelpFormatter)
    ap.add_argument("--checkpoint", "--src", dest="src", required=True, metavar="FILE",
                    help="the classification checkpoint: .pth/.pt/.bin (needs torch), "
                         ".safetensors or .npz (required; --src is the old spelling)")
    ap.add_argument("--config", required=True,
                    help="encoder config of the checkpoint: swin_t, swin_s, swin_b, ... "
                         "(required)")
    ap.add_argument("--out", required=True, metavar="DIR",
                    help="output directory for encoder_params.npz and encoder_meta.json, "
                         "the --init-from DIR of experiments.train (required)")
    ap.add_argument("--layout", default="auto", choices=("auto", "official", "timm"),
                    help="the checkpoint's key layout: microsoft/Swin-Transformer's "
                         "(official), timm's, or auto-detected")
    return ap


@command
def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    _, report = import_checkpoint(args.src, swin_config(args.config), args.out, args.layout,
                                  args.config)
    print(f"import_swin: {args.src} ({report['layout']} layout) -> {args.out}")
    print(f"  loaded  {len(report['loaded'])} tensors")
    print(f"  skipped {len(report['skipped'])}: " + _summary(report["skipped"]))
    print(f"  fresh   {len(report['fresh'])} (not in the checkpoint, initialised by the model): "
          + _summary(report["fresh"]))
    return 0


def _summary(keys: list[str], n: int = 6) -> str:
    if not keys:
        return "-"
    more = f" ... (+{len(keys) - n})" if len(keys) > n else ""
    return ", ".join(keys[:n]) + more


if __name__ == "__main__":
    sys.exit(main())
