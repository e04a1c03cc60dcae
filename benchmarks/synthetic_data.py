"""Synthetic datasets in the real on-disk formats and at the real sizes, for rehearsing the data
path at full scale (``bench_scale.py``). The pictures are drawn (a textured table and a few
objects), not photographs: they exercise reading, decoding, labels, transforms, shards and
the iterator exactly as the real files do, and nothing learnable about grasping.

* Cornell (``make_cornell``): ``<root>/<NN>/pcdNNNNr.png`` (640x480 RGB PNG, about the size of
  the real ones), ``pcdNNNNcpos.txt`` and ``pcdNNNNcneg.txt`` (4 ``x y`` lines per rectangle,
  corner 1 -> 2 the closing direction), folders of 100 numbers as the release (885 images:
  the real count).
* VMRD (``make_vmrd``): ``JPEGImages/<id>.jpg``, ``Annotations/<id>.xml`` (VOC objects with
  ``name`` among the 31 categories, ``bndbox``, ``index``, ``father`` / ``children``,
  ``difficult``), ``Grasps/<id>.txt`` (``x1 y1 ... x4 y4 <object index>``) and
  ``ImageSets/Main/{trainval,test}.txt`` (4,683 images: 4,233 trainval and 450 test, the
  real split; 1040x780 as ``shared/data/vmrd_sample``).

Deterministic given the seed. Run: ``python benchmarks/synthetic_data.py --out DIR [--quick]``.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import cv2
import numpy as np

HERE = Path(__file__).resolve().parent
sys.path[:0] = [str(HERE.parent)]

from graspformer_jax.data.readers.vmrd import VMRD_CLASSES  # noqa: E402
from graspformer_jax.progress import Progress  # noqa: E402

CORNELL_IMAGES = 885
CORNELL_SIZE = (640, 480)
VMRD_TRAINVAL, VMRD_TEST = 4233, 450
VMRD_SIZE = (1040, 780)


def _background(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    """A table-like (H, W, 3) uint8 picture: a colour gradient with fine noise (which keeps
    the PNG about as large as a real Cornell photograph's)."""
    base = rng.uniform(60, 200, 3)
    ramp = np.linspace(-30, 30, width)[None, :, None] + np.linspace(-20, 20, height)[:, None, None]
    noise = rng.normal(0, 2, (height, width, 1))
    return np.clip(base + ramp + noise, 0, 255).astype(np.uint8)


def grasp_corners(cx: float, cy: float, opening: float, jaw: float, theta: float) -> np.ndarray:
    """(4, 2) corners of a grasp rectangle: corner 1 -> 2 along the closing direction
    ``theta`` (radians, image axes), ``opening`` long, ``jaw`` wide."""
    d = np.array([math.cos(theta), math.sin(theta)]) * opening / 2
    n = np.array([-math.sin(theta), math.cos(theta)]) * jaw / 2
    c = np.array([cx, cy])
    return np.stack([c - d - n, c + d - n, c + d + n, c - d + n])


def _object(rng, image, cx, cy, size) -> None:
    """Draw one object (a filled rotated rectangle or ellipse) at ``(cx, cy)``."""
    colour = tuple(int(v) for v in rng.integers(0, 256, 3))
    angle = float(rng.uniform(0, 180))
    axes = (int(size * rng.uniform(0.5, 1.0)), int(size * rng.uniform(0.2, 0.5)))
    if rng.random() < 0.5:
        cv2.ellipse(image, (int(cx), int(cy)), axes, angle, 0, 360, colour, -1)
    else:
        box = cv2.boxPoints(((cx, cy), (2 * axes[0], 2 * axes[1]), angle)).astype(np.int32)
        cv2.fillPoly(image, [box], colour)


def _grasps_about(rng, cx, cy, count: int, spread: float) -> list[np.ndarray]:
    return [grasp_corners(cx + rng.normal(0, spread), cy + rng.normal(0, spread),
                          rng.uniform(25, 60), rng.uniform(12, 24), rng.uniform(-math.pi, math.pi))
            for _ in range(count)]


def _rectangle_lines(rects: list[np.ndarray]) -> str:
    return "".join(f"{x:.1f} {y:.1f}\n" for r in rects for x, y in r)


def make_cornell(root, images: int = CORNELL_IMAGES, seed: int = 0,
                 progress: bool = True) -> Path:
    """Write ``images`` Cornell-layout samples under ``root``; returns ``root``."""
    root = Path(root)
    rng = np.random.default_rng(seed)
    width, height = CORNELL_SIZE
    bar = Progress(images, "synthetic Cornell", unit="img", enabled=progress)
    for k in range(images):
        number = 100 + k  # pcd0100 ... as the release, 100 a folder
        folder = root / f"{number // 100:02d}"
        folder.mkdir(parents=True, exist_ok=True)
        stem = folder / f"pcd{number:04d}"
        image = _background(rng, width, height)
        cx, cy = rng.uniform(240, 400), rng.uniform(160, 320)  # inside the 140,60,360 crop
        _object(rng, image, cx, cy, 60)
        cv2.imwrite(f"{stem}r.png", image[:, :, ::-1])
        positives = _grasps_about(rng, cx, cy, int(rng.integers(3, 11)), 12)
        negatives = _grasps_about(rng, cx, cy, int(rng.integers(1, 6)), 25)
        Path(f"{stem}cpos.txt").write_text(_rectangle_lines(positives))
        Path(f"{stem}cneg.txt").write_text(_rectangle_lines(negatives))
        bar.update(1)
    bar.close()
    return root


def vmrd_annotation(image_id: str, size: tuple[int, int], objects: list[dict]) -> str:
    """A VMRD ``Annotations/<id>.xml`` text for ``objects`` (name, box xyxy 1-based, index,
    fathers, children, difficult)."""
    def nums(tag, values):
        return f"<{tag}>" + "".join(f"<num>{v}</num>" for v in values) + f"</{tag}>"

    body = "".join(
        f"<object><name>{o['name']}</name><pose>Unspecified</pose><truncated>0</truncated>"
        f"<difficult>{int(o['difficult'])}</difficult><bndbox><xmin>{o['box'][0]}</xmin>"
        f"<ymin>{o['box'][1]}</ymin><xmax>{o['box'][2]}</xmax><ymax>{o['box'][3]}</ymax>"
        f"</bndbox><index>{o['index']}</index>{nums('father', o['fathers'])}"
        f"{nums('children', o['children'])}</object>\n" for o in objects)
    return (f"<annotation><folder>VMRD</folder><filename>{image_id}.jpg</filename><size>"
            f"<width>{size[0]}</width><height>{size[1]}</height><depth>3</depth></size>\n"
            f"{body}</annotation>\n")


def _vmrd_scene(rng, image_id: str, root: Path) -> None:
    """One VMRD image with 2-5 objects (each on the previous one: a manipulation chain),
    3-12 grasps each."""
    width, height = VMRD_SIZE
    image = _background(rng, width, height)
    n = int(rng.integers(2, 6))
    objects, lines = [], []
    for index in range(1, n + 1):
        cx, cy = rng.uniform(150, width - 150), rng.uniform(120, height - 120)
        size = float(rng.uniform(40, 100))
        _object(rng, image, cx, cy, size)
        box = [int(max(1, cx - size)), int(max(1, cy - size)), int(min(width, cx + size)),
               int(min(height, cy + size))]
        objects.append({"name": VMRD_CLASSES[int(rng.integers(len(VMRD_CLASSES)))], "box": box,
                        "index": index, "fathers": [index + 1] if index < n else [],
                        "children": [index - 1] if index > 1 else [],
                        "difficult": bool(rng.random() < 0.05)})
        for r in _grasps_about(rng, cx, cy, int(rng.integers(3, 13)), size / 4):
            lines.append(" ".join(f"{v:.1f}" for v in r.ravel()) + f" {index}\n")
    cv2.imwrite(str(root / "JPEGImages" / f"{image_id}.jpg"), image[:, :, ::-1],
                [cv2.IMWRITE_JPEG_QUALITY, 90])
    (root / "Annotations" / f"{image_id}.xml").write_text(
        vmrd_annotation(image_id, VMRD_SIZE, objects))
    (root / "Grasps" / f"{image_id}.txt").write_text("".join(lines))


def make_vmrd(root, trainval: int = VMRD_TRAINVAL, test: int = VMRD_TEST, seed: int = 0,
              progress: bool = True) -> Path:
    """Write a VMRD-layout tree of ``trainval + test`` images under ``root``; returns it."""
    root = Path(root)
    for sub in ("JPEGImages", "Annotations", "Grasps", "ImageSets/Main"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    ids = [f"{k:05d}" for k in range(1, trainval + test + 1)]
    bar = Progress(len(ids), "synthetic VMRD", unit="img", enabled=progress)
    for image_id in ids:
        _vmrd_scene(rng, image_id, root)
        bar.update(1)
    bar.close()
    order = rng.permutation(len(ids))
    sets = {"trainval": sorted(ids[i] for i in order[:trainval]),
            "test": sorted(ids[i] for i in order[trainval:])}
    for name, members in sets.items():
        (root / "ImageSets" / "Main" / f"{name}.txt").write_text("\n".join(members) + "\n")
    return root


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python benchmarks/synthetic_data.py",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, required=True, help="folder for cornell/ and vmrd/")
    p.add_argument("--quick", action="store_true",
                   help="40 Cornell and 60 VMRD images (default: the real 885 and 4,683)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    args = p.parse_args(argv)
    cornell_n, (tv, te) = (40, (50, 10)) if args.quick else (CORNELL_IMAGES,
                                                              (VMRD_TRAINVAL, VMRD_TEST))
    make_cornell(args.out / "cornell", cornell_n, args.seed)
    make_vmrd(args.out / "vmrd", tv, te, args.seed)
    return 0


if __name__ == "__main__":
    sys.exit(main())
