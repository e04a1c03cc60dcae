"""Jacquard dataset reader.

Layout: ``<root>/<object id>/<view>_<object id>_{RGB.png, grasps.txt, perfect_depth.tiff,
mask.png}`` (1024x1024). Each grasp line is ``x;y;theta;w;h``: centre (column, row) in pixels,
``theta`` in degrees, ``w`` the opening, ``h`` the jaw size. Jacquard measures ``theta`` with
image rows growing downwards, i.e. clockwise on screen, so our counter-clockwise angle is
``-theta`` (checked against the object masks; see ``docs/data.md``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from graspformer_jax import geometry
from graspformer_jax.data.readers.sample import (
    PROBLEMS,
    DataError,
    ReadReport,
    Sample,
    grasp_problem,
    read_depth,
    read_rgb,
    reject_rectangle,
)

#: A view's files are ``<stem>_<ending>``: the RGB image, the depth images, the object mask.
RGB_ENDING = "RGB.png"
DEPTH_ENDINGS = ("perfect_depth.tiff", "stereo_depth.tiff")
MASK_ENDING = "mask.png"


def find_jacquard_views(root) -> list[Path]:
    """Sorted view stems ``<root>/<object>/<view>_<object>`` (from ``*_grasps.txt`` and
    ``*_RGB.png`` files, one or two folder levels below ``root`` or in it)."""
    root = Path(root)
    if not root.is_dir():
        raise DataError(f"{root}: Jacquard source folder does not exist", "missing_source")
    stems = set()
    for pattern in ("*_grasps.txt", "*/*_grasps.txt", "*/*/*_grasps.txt",
                    "*_RGB.png", "*/*_RGB.png", "*/*/*_RGB.png"):
        for f in root.glob(pattern):
            stems.add(f.parent / f.name.rsplit("_", 1)[0])
    return sorted(stems, key=lambda p: (p.parent.name, p.name))


def view_file(stem, suffix: str) -> Path:
    """The file ``<stem>_<suffix>`` of a view (suffix e.g. ``RGB.png``)."""
    stem = Path(stem)
    return stem.with_name(f"{stem.name}_{suffix}")


def object_of(stem) -> str:
    """The object id of a view (its folder name)."""
    return Path(stem).parent.name


def jacquard_source_id(stem) -> str:
    """``jacquard/<object id>/<view>``."""
    stem = Path(stem)
    return f"jacquard/{stem.parent.name}/{stem.name.split('_', 1)[0]}"


def jacquard_to_grasps(rows) -> np.ndarray:
    """(N, 5) Jacquard rows ``[x, y, theta_deg, w, h]`` -> our grasps ``[x, y, w, h, theta]``
    (theta in radians, counter-clockwise on screen: the negated Jacquard angle, wrapped)."""
    r = np.asarray(rows, np.float64).reshape(-1, 5)
    theta = geometry.wrap_angle(-np.deg2rad(r[:, 2]))
    return np.stack([r[:, 0], r[:, 1], r[:, 3], r[:, 4], theta], axis=-1)


def read_jacquard_grasps(path, *, report: ReadReport | None = None,
                         strict: bool = False) -> np.ndarray:
    """Parse a ``*_grasps.txt`` file into (N, 5) grasps (our convention). A line that is not 5
    ``;``-separated numbers raises ``DataError`` naming file and line; non-finite or zero-size
    grasps are skipped and counted (errors when ``strict``)."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as err:
        raise DataError(f"{path}: cannot read grasp file ({err})", "missing_label") from err
    rows = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        if not raw.strip():
            continue
        fields = raw.strip().split(";")
        if len(fields) != 5:
            raise DataError(f"{path}:{lineno}: expected 5 values 'x;y;theta;w;h', got "
                            f"{raw.strip()!r}", "malformed_label")
        try:
            values = [float(v) for v in fields]
        except ValueError as err:
            raise DataError(f"{path}:{lineno}: non-numeric value in {raw.strip()!r}",
                            "malformed_label") from err
        reason = grasp_problem(values)
        if reason is not None:
            reject_rectangle(report, reason, f"{path}:{lineno}: grasp with {PROBLEMS[reason]}",
                             strict=strict)
            continue
        rows.append(values)
    return jacquard_to_grasps(np.asarray(rows, np.float64).reshape(-1, 5))


def read_jacquard_sample(stem, *, report: ReadReport | None = None, strict: bool = False,
                         with_depth: bool = False) -> Sample:
    """Read one view from its stem ``.../<view>_<object>``; ``DataError`` for a missing or
    corrupt image or grasp file, or no valid grasp."""
    grasp_path = view_file(stem, "grasps.txt")
    if not grasp_path.is_file():
        raise DataError(f"{grasp_path}: grasp file is missing", "missing_label")
    grasps = read_jacquard_grasps(grasp_path, report=report, strict=strict)
    if len(grasps) == 0:
        raise DataError(f"{grasp_path}: no valid grasp", "no_positive_grasp")
    image = read_rgb(view_file(stem, RGB_ENDING))
    depth = read_depth(view_file(stem, DEPTH_ENDINGS[0])) if with_depth else None
    n = len(grasps)
    return Sample(image=image, grasps=grasps, classes=np.zeros(n, np.int32),
                  instances=np.zeros(n, np.int32), source_id=jacquard_source_id(stem),
                  depth=depth, object_id=object_of(stem))
