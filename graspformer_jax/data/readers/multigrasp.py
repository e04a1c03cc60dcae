"""Reader of grasp crops in the annotation format of grasp_multiObject_multiGrasp (Chu, Xu &
Vela, RA-L 2018), as ``shared/data/cornell_crops`` holds 528 Cornell scenes.

Layout: ``<root>/Images/<stem>.png`` (or ``.jpg``), ``<root>/Annotations/<stem>.txt`` and
optionally ``<root>/ImageSets/train.txt`` (the stems it lists; without it, every annotation
file). Each annotation line is ``cls xmin ymin xmax ymax``: the rectangle's own opening and jaw
size drawn as an axis-aligned box about its centre, and its angle quantised into a class,
``cls = round((theta_deg + 90) / 10) + 1`` in 1..19 (1 and 19 are the same orientation). So a
line reads back as centre = the box's centre, ``w = xmax - xmin`` (the opening),
``h = ymax - ymin``, ``theta = (cls - 1) * 10 deg - 90 deg`` counter-clockwise on screen
(within +-5 deg of the original). The whole image is the model's view (crop ``"full"``).

Scenes: a stem ``pcd0201r_preprocessed_2`` is crop 2 of scene ``pcd0201``; every crop of a
scene carries the scene as its ``object_id``, so scene-wise and block splits keep a scene on
one side (``scene_of``). Stems without a ``_<k>`` suffix are scenes of their own.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from graspformer_jax import geometry
from graspformer_jax.data.readers.sample import (
    MAX_COORD,
    PROBLEMS,
    DataError,
    ReadReport,
    Sample,
    read_each,
    read_rgb,
    reject_rectangle,
)

IMAGES_DIR, ANNOTATIONS_DIR, IMAGE_SETS_DIR = "Images", "Annotations", "ImageSets"
IMAGE_SET_FILE = "train.txt"
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
#: Angle classes: ``cls`` 1..``ANGLE_CLASSES``, ``ANGLE_STEP_DEG`` apart from -90 deg.
ANGLE_CLASSES = 19
ANGLE_STEP_DEG = 10.0
SOURCE_PREFIX = "multigrasp"

_CROP_STEM = re.compile(r"^(?P<scene>.+?)(?:r?_preprocessed)?_(?P<crop>\d+)$")
_DIGITS = re.compile(r"\d+")

# The reasons a rectangle line is skipped, beside the shared ones (``sample.PROBLEMS``).
PROBLEMS_HERE = {**PROBLEMS, "bad_class": f"an angle class outside 1..{ANGLE_CLASSES}"}


def is_multigrasp_folder(root) -> bool:
    """True for a folder holding ``Images/`` and ``Annotations/*.txt`` (and no VMRD
    ``Grasps/``)."""
    root = Path(root)
    return ((root / IMAGES_DIR).is_dir() and (root / ANNOTATIONS_DIR).is_dir()
            and not (root / "Grasps").is_dir()
            and any((root / ANNOTATIONS_DIR).glob("*.txt")))


def find_multigrasp_stems(root) -> list[str]:
    """The stems to read, sorted: those of ``ImageSets/train.txt`` when present, else every
    ``Annotations/*.txt``. DataError when the folder is missing."""
    root = Path(root)
    if not root.is_dir():
        raise DataError(f"{root}: crop folder does not exist", "missing_source")
    listed = root / IMAGE_SETS_DIR / IMAGE_SET_FILE
    if listed.is_file():
        stems = {line.strip() for line in listed.read_text().splitlines() if line.strip()}
    else:
        stems = {p.stem for p in (root / ANNOTATIONS_DIR).glob("*.txt")}
    return sorted(stems, key=lambda s: (scene_key(scene_of(s)), s))


def scene_of(stem: str) -> str:
    """The scene a crop belongs to: ``pcd0201r_preprocessed_2`` -> ``pcd0201``,
    ``shelf_3`` -> ``shelf``; a stem without a ``_<k>`` suffix is its own scene."""
    match = _CROP_STEM.match(stem)
    return match.group("scene") if match else stem


def scene_key(scene: str) -> tuple[int, str]:
    """Sort key of a scene id: its first number (Cornell's ``pcdNNNN``), then the name;
    scenes without a number sort after numbered ones."""
    match = _DIGITS.search(scene)
    return (int(match.group()) if match else 1 << 62, scene)


def source_id_of(stem: str) -> str:
    """``multigrasp/<stem>``."""
    return f"{SOURCE_PREFIX}/{stem}"


def line_to_grasp(cls: float, xmin: float, ymin: float, xmax: float,
                  ymax: float) -> np.ndarray:
    """One annotation line -> a (5,) grasp ``[x, y, w, h, theta]`` (theta in radians,
    counter-clockwise on screen, wrapped to [-pi/2, pi/2))."""
    theta = np.deg2rad((cls - 1) * ANGLE_STEP_DEG - 90.0)
    return np.array([(xmin + xmax) / 2, (ymin + ymax) / 2, xmax - xmin, ymax - ymin,
                     float(geometry.wrap_angle(theta))], np.float64)


def line_problem(values) -> str | None:
    """Why ``[cls, xmin, ymin, xmax, ymax]`` is not a usable rectangle (a key of
    ``PROBLEMS_HERE``), or None."""
    v = np.asarray(values, np.float64)
    if not np.isfinite(v).all():
        return "nan_value"
    if v[0] != round(v[0]) or not 1 <= v[0] <= ANGLE_CLASSES:
        return "bad_class"
    if np.abs(v[1:]).max() > MAX_COORD:
        return "out_of_range"
    return "degenerate" if v[3] <= v[1] or v[4] <= v[2] else None


def read_annotations(path, *, report: ReadReport | None = None,
                     strict: bool = False) -> np.ndarray:
    """Parse an annotation file into (N, 5) grasps. A line that is not 5 numbers raises
    DataError naming file and line; a bad class or box is skipped and counted in ``report``
    (``strict``: an error)."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as err:
        raise DataError(f"{path}: cannot read annotation file ({err})", "missing_label") from err
    grasps = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        fields = raw.split()
        if not fields:
            continue
        try:
            values = [float(f) for f in fields]
        except ValueError as err:
            raise DataError(f"{path}:{lineno}: non-numeric value in {raw.strip()!r}",
                            "malformed_label") from err
        if len(values) != 5:
            raise DataError(f"{path}:{lineno}: expected 5 numbers 'cls xmin ymin xmax ymax', "
                            f"got {raw.strip()!r}", "malformed_label")
        reason = line_problem(values)
        if reason is not None:
            reject_rectangle(report, reason, f"{path}:{lineno}: rectangle with "
                             f"{PROBLEMS_HERE[reason]}", strict=strict)
            continue
        grasps.append(line_to_grasp(*values))
    return np.asarray(grasps, np.float64).reshape(-1, 5)


def image_path(root, stem: str) -> Path:
    """``Images/<stem>.<png|jpg|jpeg>``, the first that exists (the ``.png`` path when none)."""
    images = Path(root) / IMAGES_DIR
    for suffix in IMAGE_SUFFIXES:
        if (images / f"{stem}{suffix}").is_file():
            return images / f"{stem}{suffix}"
    return images / f"{stem}{IMAGE_SUFFIXES[0]}"


def read_multigrasp_sample(root, stem: str, *, report: ReadReport | None = None,
                           strict: bool = False) -> Sample:
    """Read one crop; DataError for a missing, unreadable or empty annotation file (or one
    with no usable rectangle) and a missing or unreadable image."""
    path = Path(root) / ANNOTATIONS_DIR / f"{stem}.txt"
    if not path.is_file():
        raise DataError(f"{path}: annotation file is missing", "missing_label")
    grasps = read_annotations(path, report=report, strict=strict)
    if len(grasps) == 0:
        empty = not path.read_text().strip()
        raise DataError(f"{path}: {'empty annotation file' if empty else 'no usable rectangle'}",
                        "empty_label" if empty else "no_positive_grasp")
    image = read_rgb(image_path(root, stem))
    n = len(grasps)
    return Sample(image=image, grasps=grasps, classes=np.zeros(n, np.int32),
                  instances=np.zeros(n, np.int32), source_id=source_id_of(stem),
                  object_id=scene_of(stem))


def iter_multigrasp(root, *, report: ReadReport | None = None,
                    strict: bool = False) -> Iterator[Sample]:
    """Yield the Samples under ``root``; crops with a problem are skipped with a message in
    ``report`` (``strict=True`` raises instead)."""
    report = report if report is not None else ReadReport()

    def read_one(stem):
        return read_multigrasp_sample(root, stem, report=report, strict=strict)

    yield from read_each(find_multigrasp_stems(root), read_one, report, strict=strict)
