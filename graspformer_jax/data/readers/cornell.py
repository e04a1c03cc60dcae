"""Cornell grasping dataset reader.

Layout: ``<root>/<folder>/pcdNNNNr.png`` (RGB 640x480), ``pcdNNNNcpos.txt`` / ``pcdNNNNcneg.txt``
(4 lines ``x y`` per rectangle, x = column), optional ``pcdNNNNd.tiff`` depth; ``root`` may also be
one folder holding the files directly. Corner 1 -> corner 2 is the closing direction
(``geometry.rectangles_to_grasps``). Rectangles with a NaN corner are skipped and counted.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from graspformer_jax import geometry
from graspformer_jax.data.readers.sample import (
    PROBLEMS,
    DataError,
    ReadReport,
    Sample,
    read_depth,
    read_each,
    read_rgb,
    rectangle_problem,
    reject_rectangle,
)

#: The embedded default data: 20 samples of Cornell folder 01 (see its README.md).
EMBEDDED_CORNELL = Path(__file__).resolve().parents[2] / "assets" / "cornell_mini"
#: A hand-made object-id map for the 70 Cornell samples in ``shared/data/cornell_sample`` (and
#: so the embedded subset): consecutive images of the same object grouped by eye.
EMBEDDED_CORNELL_OBJECTS = EMBEDDED_CORNELL / "objects.txt"
#: The default label-free crop ``(x0, y0, side)`` in source pixels: a 360 px square centred on
#: the 640x480 image centre (columns 140..499, rows 60..419). See ``docs/data.md``.
CORNELL_CROP = (140, 60, 360)

_STEM = re.compile(r"^pcd(\d{4})$")
#: A sample's files are its stem (``pcdNNNN``) and these endings: the RGB image, the depth.
RGB_ENDING = "r.png"
DEPTH_ENDING = "d.tiff"


def read_rectangles(path, *, report: ReadReport | None = None,
                    strict: bool = False) -> np.ndarray:
    """Parse a Cornell rectangle file into (N, 4, 2) float64 corners.

    Blank lines are ignored. A line that is not two numbers, or a line count that is not a
    multiple of 4, raises ``DataError`` naming the file (and line). Rectangles with a non-finite
    corner or zero area are skipped and counted in ``report`` (``strict`` makes them errors).
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as err:
        raise DataError(f"{path}: cannot read label file ({err})", "missing_label") from err
    points, lines = [], []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        fields = raw.split()
        if not fields:
            continue
        if len(fields) != 2:
            raise DataError(f"{path}:{lineno}: expected 2 numbers 'x y', got {raw.strip()!r}",
                            "malformed_label")
        try:
            points.append((float(fields[0]), float(fields[1])))
        except ValueError as err:
            raise DataError(f"{path}:{lineno}: non-numeric value in {raw.strip()!r}",
                            "malformed_label") from err
        lines.append(lineno)
    if len(points) % 4:
        raise DataError(f"{path}: {len(points)} point lines, not a multiple of 4 "
                        "(4 corners per rectangle)", "malformed_label")
    rects = np.asarray(points, dtype=np.float64).reshape(-1, 4, 2)
    keep = np.ones(len(rects), dtype=bool)
    for i, rect in enumerate(rects):
        reason = rectangle_problem(rect)
        if reason is not None:
            where = f"{path}:{lines[4 * i]}-{lines[4 * i + 3]}"
            reject_rectangle(report, reason, f"{where}: rectangle {i} has {PROBLEMS[reason]}",
                             strict=strict)
            keep[i] = False
    return rects[keep]


def find_cornell_stems(root) -> list[Path]:
    """Sorted sample stems (``.../pcdNNNN``) under ``root`` (its folders or itself)."""
    root = Path(root)
    if not root.is_dir():
        raise DataError(f"{root}: Cornell source folder does not exist", "missing_source")
    stems = set()
    for pattern in ("pcd*cpos.txt", "*/pcd*cpos.txt", "pcd*r.png", "*/pcd*r.png"):
        for f in root.glob(pattern):
            name = f.name[: 7]
            if _STEM.match(name):
                stems.add(f.parent / name)
    return sorted(stems, key=lambda p: (p.parent.name, p.name))


def cornell_source_id(stem: Path) -> str:
    """``cornell/<folder>/pcdNNNN``."""
    return f"cornell/{stem.parent.name}/{stem.name}"


def read_cornell_sample(stem, *, report: ReadReport | None = None, strict: bool = False,
                        with_depth: bool = False, with_negatives: bool = True,
                        object_id=None) -> Sample:
    """Read one sample from its stem path ``.../pcdNNNN``. Raises ``DataError`` for a missing or
    corrupt image, a malformed label file, or no valid positive rectangle."""
    stem = Path(stem)
    pos_path = stem.with_name(stem.name + "cpos.txt")
    if not pos_path.is_file():
        raise DataError(f"{pos_path}: positive label file is missing", "missing_label")
    pos = read_rectangles(pos_path, report=report, strict=strict)
    negatives = None
    neg_path = stem.with_name(stem.name + "cneg.txt")
    if with_negatives and neg_path.is_file():
        negatives = geometry.rectangles_to_grasps(
            read_rectangles(neg_path, report=report, strict=strict))
    if len(pos) == 0:
        raise DataError(f"{pos_path}: no valid positive grasp rectangle", "no_positive_grasp")
    image = read_rgb(stem.with_name(stem.name + RGB_ENDING))
    depth = read_depth(stem.with_name(stem.name + DEPTH_ENDING)) if with_depth else None
    grasps = geometry.rectangles_to_grasps(pos)
    n = len(grasps)
    return Sample(image=image, grasps=grasps, classes=np.zeros(n, np.int32),
                  instances=np.zeros(n, np.int32), source_id=cornell_source_id(stem),
                  depth=depth, object_id=object_id, negatives=negatives)


def load_object_map(path) -> dict[str, str]:
    """Read an object-id map: one ``<image id> <object id>`` per line (whitespace or comma
    separated, ``#`` comments, further columns ignored). Image ids are Cornell numbers
    (``0100``/``100``) or stems (``pcd0100``); keys come back as 4-digit strings."""
    path = Path(path)
    mapping = {}
    for lineno, raw in enumerate(path.read_text().splitlines(), start=1):
        line = raw.split("#", 1)[0].replace(",", " ").split()
        if not line:
            continue
        if len(line) < 2:
            raise DataError(f"{path}:{lineno}: expected '<image id> <object id>'", "bad_map")
        image_id = line[0].removeprefix("pcd")
        if not image_id.isdigit():
            raise DataError(f"{path}:{lineno}: image id {line[0]!r} is not a number", "bad_map")
        mapping[f"{int(image_id):04d}"] = line[1]
    return mapping


def iter_cornell(root, *, report: ReadReport | None = None, strict: bool = False,
                 with_depth: bool = False, object_map: dict | None = None,
                 stems: list | None = None) -> Iterator[Sample]:
    """Yield the Samples under ``root``; images with a problem are skipped with a message in
    ``report`` (``strict=True`` raises instead)."""
    report = report if report is not None else ReadReport()

    def read_one(stem):
        object_id = None if object_map is None else object_map.get(Path(stem).name[3:])
        return read_cornell_sample(stem, report=report, strict=strict, with_depth=with_depth,
                                   object_id=object_id)

    stems = stems if stems is not None else find_cornell_stems(root)
    yield from read_each(stems, read_one, report, strict=strict)
