"""The record every reader yields (``Sample``) and the report of what a reader skipped."""

from __future__ import annotations

import dataclasses
from collections import Counter
from pathlib import Path

import cv2
import numpy as np

from graspformer_jax import geometry
from graspformer_jax.errors import GraspformerError


class DataError(GraspformerError, ValueError):
    """Bad input data; the message names the file (and line where there is one) and the problem.

    ``reason`` is a short machine-readable key (e.g. ``"missing_image"``) used in reports.
    """

    def __init__(self, message: str, reason: str = "invalid"):
        super().__init__(message)
        self.reason = reason


def read_rgb(path) -> np.ndarray:
    """Read an image file as (H, W, 3) uint8 RGB; DataError naming the file if missing/corrupt."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: image file is missing", "missing_image")
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise DataError(f"{path}: image cannot be decoded (corrupt or not an image)",
                        "corrupt_image")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def read_depth(path) -> np.ndarray:
    """Read a single-channel depth image (e.g. float32 TIFF) as (H, W) float32."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: depth file is missing", "missing_depth")
    depth = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if depth is None or depth.ndim != 2:
        raise DataError(f"{path}: depth cannot be decoded as a one-channel image", "corrupt_depth")
    return depth.astype(np.float32)


@dataclasses.dataclass
class Sample:
    """One labelled image, in the source image's pixels (see ``docs/interfaces.md``).

    ``image`` (H, W, 3) uint8 RGB; ``grasps`` (N, 5) float64 ``[x, y, w, h, theta]`` (positives);
    ``classes`` (N,) int32 (0 on Cornell/Jacquard, VMRD category 0..30); ``instances`` (N,) int32
    (object instance per grasp, 0 when there is one object); ``source_id`` e.g.
    ``cornell/01/pcd0100``; ``depth`` optional (H, W) float32; ``object_id`` optional;
    ``boxes`` optional (M, 4) float64 xyxy 0-based pixels with ``box_classes`` / ``box_instances``
    (M,) int32; ``negatives`` optional (K, 5) float64 negative rectangles (Cornell ``cneg``), kept
    apart and never used as training targets.
    """

    image: np.ndarray
    grasps: np.ndarray
    classes: np.ndarray
    instances: np.ndarray
    source_id: str
    depth: np.ndarray | None = None
    object_id: str | int | None = None
    boxes: np.ndarray | None = None
    box_classes: np.ndarray | None = None
    box_instances: np.ndarray | None = None
    negatives: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = len(self.grasps)
        if self.image.ndim != 3 or self.image.shape[2] != 3 or self.image.dtype != np.uint8:
            raise DataError(f"{self.source_id}: image must be (H, W, 3) uint8, got "
                            f"{self.image.shape} {self.image.dtype}")
        if self.grasps.shape != (n, 5) or len(self.classes) != n or len(self.instances) != n:
            raise DataError(f"{self.source_id}: grasps {self.grasps.shape}, classes "
                            f"{self.classes.shape} and instances {self.instances.shape} disagree")


@dataclasses.dataclass
class ReadReport:
    """Counts of what a reader read, kept and skipped, with reasons.

    ``skipped_rectangles`` / ``skipped_images`` count by reason; ``messages`` holds one line per
    skip naming the file (capped at ``max_messages``).
    """

    images_read: int = 0
    images_kept: int = 0
    grasps_kept: int = 0
    negatives_kept: int = 0
    skipped_rectangles: Counter = dataclasses.field(default_factory=Counter)
    skipped_images: Counter = dataclasses.field(default_factory=Counter)
    messages: list = dataclasses.field(default_factory=list)
    max_messages: int = 200

    def skip_rectangle(self, reason: str, message: str, count: int = 1) -> None:
        self.skipped_rectangles[reason] += count
        self._note(message)

    def skip_image(self, reason: str, message: str) -> None:
        self.skipped_images[reason] += 1
        self._note(message)

    def _note(self, message: str) -> None:
        if len(self.messages) < self.max_messages:
            self.messages.append(message)

    @classmethod
    def from_dict(cls, d: dict) -> ReadReport:
        """Rebuild a report from ``as_dict()`` output (to resume counting)."""
        return cls(images_read=d["images_read"], images_kept=d["images_kept"],
                   grasps_kept=d["grasps_kept"], negatives_kept=d["negatives_kept"],
                   skipped_rectangles=Counter(d["skipped_rectangles"]),
                   skipped_images=Counter(d["skipped_images"]), messages=list(d["messages"]))

    def as_dict(self) -> dict:
        return {
            "images_read": self.images_read,
            "images_kept": self.images_kept,
            "grasps_kept": self.grasps_kept,
            "negatives_kept": self.negatives_kept,
            "skipped_rectangles": dict(self.skipped_rectangles),
            "skipped_images": dict(self.skipped_images),
            "messages": list(self.messages),
        }


#: Pixel coordinates farther than this from the origin lie outside any real image: such a
#: rectangle is skipped before any arithmetic on it (which would overflow near 1e308).
MAX_COORD = 1e6


def rectangle_problem(corners) -> str | None:
    """Why a (4, 2) corner array is not a usable grasp rectangle: ``"nan_corner"`` (a
    non-finite corner), ``"out_of_range"`` (a coordinate beyond +-``MAX_COORD`` px),
    ``"degenerate"`` (zero opening or jaw size); None when it is usable."""
    corners = np.asarray(corners, np.float64)
    if not np.isfinite(corners).all():
        return "nan_corner"
    if np.abs(corners).max() > MAX_COORD:
        return "out_of_range"
    g = geometry.rectangles_to_grasps(corners[None])[0]
    return "degenerate" if g[2] <= 0 or g[3] <= 0 else None


def grasp_problem(values) -> str | None:
    """The same for a grasp given as ``x, y, theta, w, h`` values (Jacquard's lines)."""
    values = np.asarray(values, np.float64)
    if not np.isfinite(values).all():
        return "nan_value"
    if np.abs(values[[0, 1, 3, 4]]).max() > MAX_COORD:
        return "out_of_range"
    return "degenerate" if values[3] <= 0 or values[4] <= 0 else None


PROBLEMS = {"nan_corner": "a NaN corner", "nan_value": "a NaN value",
            "out_of_range": f"a coordinate beyond +-{MAX_COORD:.0e} px",
            "degenerate": "zero size"}


def reject_rectangle(report: ReadReport | None, reason: str, message: str, *,
                     strict: bool) -> None:
    """One bad rectangle: a DataError(``message``, ``reason``) when ``strict``, else counted in
    ``report`` as skipped."""
    if strict:
        raise DataError(message, reason)
    if report is not None:
        report.skip_rectangle(reason, message + ", skipped")


def read_each(items, read_one, report: ReadReport, *, strict: bool):
    """Yield ``read_one(item)`` for each item, counting images and grasps in ``report``; an item
    whose read raises DataError is skipped and counted (re-raised when ``strict``)."""
    for item in items:
        report.images_read += 1
        try:
            sample = read_one(item)
        except DataError as err:
            if strict:
                raise
            report.skip_image(err.reason, str(err))
            continue
        report.images_kept += 1
        report.grasps_kept += len(sample.grasps)
        report.negatives_kept += 0 if sample.negatives is None else len(sample.negatives)
        yield sample
