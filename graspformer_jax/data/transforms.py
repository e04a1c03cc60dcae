"""Deterministic, label-free image transforms: square crop -> resize -> rotation about the centre.

Pixel convention: integer coordinates are pixel centres, so pixel ``i`` spans ``[i - 0.5,
i + 0.5)`` and an ``S x S`` image spans ``[-0.5, S - 0.5)``. A crop box is ``(x0, y0, side)``
in source pixels (columns ``x0 .. x0 + side - 1``, rows ``y0 .. y0 + side - 1``); it may reach
outside the image, which is then padded with zeros. Crop + resize maps a source point to
``(p - (x0, y0) + 0.5) * size / side - 0.5`` (cv2.resize's own mapping), and a rotation by
``degrees`` is counter-clockwise on screen about ``((S - 1) / 2, (S - 1) / 2)``, as
``cv2.getRotationMatrix2D``; a grasp's ``theta`` grows by the same angle. Grasps move with
``geometry.transform_grasps``; a grasp whose centre leaves the image is dropped.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from graspformer_jax import geometry
from graspformer_jax.data.readers.sample import DataError, Sample
from graspformer_jax.errors import ConfigError


def centre_crop_box(width: int, height: int, side: int | None = None) -> tuple[int, int, int]:
    """The square ``(x0, y0, side)`` centred on a ``width x height`` image (``side`` defaults
    to the shorter image side)."""
    side = int(min(width, height) if side is None else side)
    return ((width - side) // 2, (height - side) // 2, side)


def size_key(width: int, height: int) -> str:
    """``"640x480"``: how an image size is written in shard manifests and bundles
    (``report["source_sizes"]``, ``train_data["source_sizes"]``)."""
    return f"{int(width)}x{int(height)}"


def as_crop_box(crop_box) -> tuple[int, int, int]:
    """Validate a crop box ``(x0, y0, side)``: three integers, ``side > 0``."""
    try:
        x0, y0, side = (int(v) for v in crop_box)
        exact = (x0, y0, side) == tuple(float(v) for v in crop_box)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"crop box must be (x0, y0, side) integers, got {crop_box!r}") from err
    if side <= 0 or not exact:
        raise ConfigError(f"crop box must be (x0, y0, side) integers with side > 0, "
                          f"got {crop_box!r}")
    return x0, y0, side


#: The label-free crops named by a word (a box is given as ``(x0, y0, side)``).
CROP_NAMES = ("centre", "center", "pad", "full")


def parse_crop(spec) -> str | tuple[int, int, int]:
    """The one parser of crop specs (CLIs, configs, bundles, shard manifests): a name of
    ``CROP_NAMES``, ``"x0,y0,side"`` text or an ``(x0, y0, side)`` sequence -> the name or an
    int triple. ConfigError for anything else."""
    if isinstance(spec, str):
        text = spec.strip()
        if text in CROP_NAMES:
            return text
        if "," not in text:
            raise ConfigError(f"crop {spec!r}: expected centre, pad, full or x0,y0,side")
        spec = text.strip("()[] ").split(",")
    return as_crop_box(spec)


def resolve_crop(spec, width: int, height: int) -> tuple[int, int, int]:
    """The crop box of one ``width x height`` image for a crop spec (:func:`parse_crop`):
    ``"centre"`` the centred square of the shorter side; ``"pad"`` the centred square of the
    longer side (the whole image letterboxed with zeros); ``"full"`` the whole (square) image;
    a box as it is."""
    spec = parse_crop(spec)
    if spec in ("centre", "center"):
        return centre_crop_box(width, height)
    if spec == "pad":
        return centre_crop_box(width, height, max(width, height))
    if spec == "full":
        if width != height:
            raise DataError(f"crop 'full' needs a square image, got {width}x{height}",
                            "bad_crop")
        return (0, 0, width)
    return spec


def _as3x3(m) -> np.ndarray:
    out = np.eye(3)
    out[:2] = np.asarray(m, np.float64).reshape(2, 3)
    return out


def compose(*matrices) -> np.ndarray:
    """Compose 2x3 affine matrices, applied right to left: ``compose(a, b)`` = a after b."""
    out = np.eye(3)
    for m in matrices:
        out = out @ _as3x3(m)
    return out[:2]


def invert(matrix) -> np.ndarray:
    """Inverse of a 2x3 affine matrix."""
    return np.linalg.inv(_as3x3(matrix))[:2]


def crop_resize_matrix(crop_box, size: int) -> np.ndarray:
    """2x3 matrix taking source pixels to the ``size x size`` crop-and-resize output."""
    x0, y0, side = as_crop_box(crop_box)
    s = size / side
    return np.array([[s, 0.0, (0.5 - x0) * s - 0.5], [0.0, s, (0.5 - y0) * s - 0.5]])


def rotation_matrix(degrees: float, size: int) -> np.ndarray:
    """2x3 matrix rotating a ``size x size`` image by ``degrees`` counter-clockwise on screen
    about its centre."""
    c = (size - 1) / 2.0
    return cv2.getRotationMatrix2D((c, c), float(degrees), 1.0)


def sample_matrix(crop_box, size: int, degrees: float = 0.0) -> np.ndarray:
    """The full source -> output map: rotation after crop and resize (2x3)."""
    return compose(rotation_matrix(degrees, size), crop_resize_matrix(crop_box, size))


def crop_and_resize(image: np.ndarray, crop_box, size: int) -> np.ndarray:
    """Crop ``(x0, y0, side)`` (zero padding outside the image) and resize to ``size x size``
    (area interpolation when shrinking, linear when enlarging)."""
    x0, y0, side = as_crop_box(crop_box)
    h, w = image.shape[:2]
    top, left = max(0, -y0), max(0, -x0)
    bottom, right = max(0, y0 + side - h), max(0, x0 + side - w)
    if top or left or bottom or right:
        image = cv2.copyMakeBorder(image, top, bottom, left, right, cv2.BORDER_CONSTANT, value=0)
        x0, y0 = x0 + left, y0 + top
    crop = image[y0: y0 + side, x0: x0 + side]
    if side == size:
        return np.ascontiguousarray(crop)
    interp = cv2.INTER_AREA if side > size else cv2.INTER_LINEAR
    return cv2.resize(crop, (size, size), interpolation=interp)


def rotate_image(image: np.ndarray, degrees: float) -> np.ndarray:
    """Rotate a square image about its centre (bilinear, zeros outside)."""
    if degrees % 360 == 0:
        return image
    size = image.shape[0]
    return cv2.warpAffine(image, rotation_matrix(degrees, size), (size, size),
                          flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def centres_inside(grasps: np.ndarray, size: int, height: int | None = None) -> np.ndarray:
    """(N,) bool: the centre of each (N, 5+) grasp row within the ``size x size`` image
    (``size x height`` when given), pixel centres at whole numbers: ``[-0.5, size - 0.5) x
    [-0.5, height - 0.5)``."""
    g = np.asarray(grasps)
    g = g.reshape(-1, 5) if g.ndim < 2 else g  # (N, 5+); an empty 1-D array is no grasp
    height = size if height is None else height
    return (g[:, 0] >= -0.5) & (g[:, 0] < size - 0.5) & (g[:, 1] >= -0.5) & (g[:, 1] < height - 0.5)


def transform_boxes(boxes: np.ndarray, matrix, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Move (M, 4) xyxy boxes with a 2x3 matrix: the transformed corners' axis-aligned box,
    clipped to the image. Returns ``(boxes, keep)`` with ``keep`` False for boxes left empty."""
    b = np.asarray(boxes, np.float64).reshape(-1, 4)
    corners = np.stack([b[:, [0, 1]], b[:, [2, 1]], b[:, [2, 3]], b[:, [0, 3]]], axis=1)
    m = np.asarray(matrix, np.float64).reshape(2, 3)
    moved = corners @ m[:, :2].T + m[:, 2]
    out = np.concatenate([moved.min(axis=1), moved.max(axis=1)], axis=1)
    out = np.clip(out, -0.5, size - 0.5)
    keep = (out[:, 2] > out[:, 0]) & (out[:, 3] > out[:, 1])
    return out, keep


@dataclasses.dataclass
class TransformedSample:
    """A sample in model-input pixels; ``crop_box``, ``size`` and ``rotation`` (degrees) say how
    to map back (``to_original``). ``negatives``: (K, 5) Cornell negative rectangles moved the
    same way (centres inside the image), None when the source has none."""

    image: np.ndarray
    grasps: np.ndarray
    classes: np.ndarray
    instances: np.ndarray
    source_id: str
    crop_box: tuple
    size: int
    rotation: float
    boxes: np.ndarray | None = None
    box_classes: np.ndarray | None = None
    box_instances: np.ndarray | None = None
    negatives: np.ndarray | None = None
    dropped_grasps: int = 0


def transform_sample(sample: Sample, crop_box, size: int = 224, degrees: float = 0.0,
                     resized: np.ndarray | None = None) -> TransformedSample:
    """Crop, resize and rotate a Sample and its labels. ``resized`` may pass a precomputed
    ``crop_and_resize(sample.image, crop_box, size)`` (to rotate one image many times)."""
    crop_box = as_crop_box(crop_box)
    if resized is None:
        resized = crop_and_resize(sample.image, crop_box, size)
    image = rotate_image(resized, degrees)
    matrix = sample_matrix(crop_box, size, degrees)
    grasps = geometry.transform_grasps(sample.grasps, matrix) if len(sample.grasps) else (
        np.zeros((0, 5)))
    keep = centres_inside(grasps, size)
    boxes = box_classes = box_instances = None
    if sample.boxes is not None:
        boxes, box_keep = transform_boxes(sample.boxes, matrix, size)
        boxes = boxes[box_keep]
        box_classes = np.asarray(sample.box_classes, np.int32)[box_keep]
        box_instances = np.asarray(sample.box_instances, np.int32)[box_keep]
    negatives = None
    if sample.negatives is not None:
        negatives = (geometry.transform_grasps(sample.negatives, matrix)
                     if len(sample.negatives) else np.zeros((0, 5)))
        negatives = negatives[centres_inside(negatives, size)]
    return TransformedSample(
        image=image, grasps=grasps[keep], classes=np.asarray(sample.classes, np.int32)[keep],
        instances=np.asarray(sample.instances, np.int32)[keep], source_id=sample.source_id,
        crop_box=crop_box, size=size, rotation=float(degrees), boxes=boxes,
        box_classes=box_classes, box_instances=box_instances, negatives=negatives,
        dropped_grasps=int((~keep).sum()))


def to_original(grasps, crop_box, size: int = 224, rotation: float = 0.0) -> np.ndarray:
    """Map (N, 5) grasps from model-input pixels back to the source image's pixels, undoing
    ``rotation`` (degrees), the resize to ``size`` and the crop ``(x0, y0, side)``. Extra
    columns after the first five (e.g. class, score) are passed through unchanged."""
    g = np.asarray(grasps, np.float64)
    g2 = g.reshape(-1, g.shape[-1]) if g.size else g.reshape(0, max(5, g.shape[-1]))
    back = geometry.transform_grasps(g2[:, :5], invert(sample_matrix(crop_box, size, rotation)))
    return np.concatenate([back, g2[:, 5:]], axis=1)


def rotation_angles(rotations: int) -> list[float]:
    """``rotations`` equally spaced angles in degrees starting at 0 (18 -> 0, 20, ..., 340)."""
    if rotations < 1:
        raise ValueError(f"rotations must be >= 1, got {rotations}")
    return [k * 360.0 / rotations for k in range(rotations)]
