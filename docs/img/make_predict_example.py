"""Make the README's picture, ``docs/img/predict_example.png``: ``predict --viz`` of the shipped
``cornell`` model on an embedded Cornell image, as a user runs it, scaled to 3/4.

    python docs/img/make_predict_example.py               # rewrites docs/img/predict_example.png
    python docs/img/make_predict_example.py --out x.png   # somewhere else

``tests/test_readme.py`` runs it and compares its output with the committed picture, so the
README shows what the code draws now; run it again after the drawing or the shipped model
changes. The image, ``pcd0119r.png`` of ``graspformer_jax/assets/cornell_mini``, is one of the
59 raw Cornell frames the shipped model trained on.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import sys
import tempfile
from pathlib import Path

import cv2

from experiments import predict
from graspformer_jax import viz
from graspformer_jax.data.readers.cornell import EMBEDDED_CORNELL

IMAGE = EMBEDDED_CORNELL / "01" / "pcd0119r.png"
OUT = Path(__file__).resolve().parent / "predict_example.png"
SCALE = 0.75  # of the picture predict writes at the image's own resolution


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python docs/img/make_predict_example.py",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default=str(OUT), help="PNG to write (default: %(default)s)")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp, contextlib.redirect_stdout(io.StringIO()):
        code = predict.main([str(IMAGE), "--viz", tmp])
        drawn = cv2.imread(str(Path(tmp) / f"{IMAGE.stem}_grasps.png"))
    if code != 0 or drawn is None:
        print(f"error: predict --viz on {IMAGE} failed (exit {code})", file=sys.stderr)
        return 2
    small = cv2.resize(drawn, None, fx=SCALE, fy=SCALE, interpolation=cv2.INTER_AREA)
    print(viz.save_png(args.out, cv2.cvtColor(small, cv2.COLOR_BGR2RGB)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
