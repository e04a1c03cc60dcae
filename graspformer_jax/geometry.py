"""Grasp geometry: the one place for grasp conventions, conversions and exact IoU.

Conventions (used everywhere in the project):

* Pixel coordinates: ``x`` is the column, ``y`` the row; rows grow downwards.
* A grasp is a float array ``[x, y, w, h, theta]``:
  ``(x, y)`` the centre in pixels, ``w`` the gripper opening in pixels (the length of the
  first rectangle edge, corner 1 -> corner 2, the closing direction), ``h`` the jaw size in
  pixels (the second edge, corner 2 -> corner 3), ``theta`` the angle of the closing direction
  to the image horizontal in **radians**, counter-clockwise as seen on screen (because rows
  grow downwards this is ``atan2(-(y2 - y1), x2 - x1)``), wrapped to ``[-pi/2, pi/2)``.
  A gripper is symmetric, so ``theta`` and ``theta + pi`` are the same grasp.
* A rectangle is a ``(4, 2)`` array of corners ``(x, y)`` in order; edge 0->1 is the closing
  direction. Arrays of grasps are ``(N, 5)``, arrays of rectangles ``(N, 4, 2)``.
* Angle bins: ``n_bins`` equal bins over ``[-90 deg, 90 deg)``; bin ``k`` covers
  ``[-pi/2 + k*pi/n, -pi/2 + (k+1)*pi/n)`` and its representative angle is its centre.

IoU is exact polygon IoU (shapely), never rasterised.
"""

from __future__ import annotations

import numpy as np
import shapely

#: The rectangle metric's thresholds: a grasp is correct when its angle is within this many
#: degrees of a labelled grasp's (folded mod 180) and their Jaccard index exceeds this.
RECTANGLE_ANGLE_DEG = 30.0
RECTANGLE_JACCARD = 0.25


def wrap_angle(theta):
    """Wrap angles (radians, any shape) to ``[-pi/2, pi/2)``: the grasp angle is mod pi."""
    theta = np.asarray(theta, dtype=np.float64)
    wrapped = np.mod(theta + np.pi / 2, np.pi) - np.pi / 2
    # mod can return exactly pi for tiny negative inputs in float arithmetic.
    return np.where(wrapped >= np.pi / 2, wrapped - np.pi, wrapped)


def angle_difference(a, b):
    """Absolute angle difference folded modulo pi, in ``[0, pi/2]`` (radians, broadcasting)."""
    d = np.abs(wrap_angle(np.asarray(a, np.float64) - np.asarray(b, np.float64)))
    return np.minimum(d, np.pi - d)


def grasps_to_rectangles(grasps) -> np.ndarray:
    """(N, 5) grasps ``[x, y, w, h, theta]`` -> (N, 4, 2) corner arrays (float64).

    Corner order: edge 0->1 runs along the closing direction (length ``w``), edge 1->2 along
    the jaws (length ``h``).
    """
    g = np.asarray(grasps, dtype=np.float64).reshape(-1, 5)
    x, y, w, h, t = (g[:, i] for i in range(5))
    # Unit vectors in (x, y-down) pixel coordinates.
    u = np.stack([np.cos(t), -np.sin(t)], axis=-1)  # closing direction
    v = np.stack([np.sin(t), np.cos(t)], axis=-1)  # jaw direction, perpendicular to u
    c = np.stack([x, y], axis=-1)
    hw = (w / 2)[:, None] * u
    hh = (h / 2)[:, None] * v
    return np.stack([c - hw - hh, c + hw - hh, c + hw + hh, c - hw + hh], axis=1)


def rectangles_to_grasps(rects) -> np.ndarray:
    """(N, 4, 2) corners -> (N, 5) grasps ``[x, y, w, h, theta]`` (float64).

    ``w = |p1 - p0|``, ``h = |p2 - p1|``, ``theta`` from the first edge, centre = corner mean.
    Non-rectangular quadrilaterals (hand labels) are accepted; the result is their best
    rectangle in this sense.
    """
    r = np.asarray(rects, dtype=np.float64).reshape(-1, 4, 2)
    centre = r.mean(axis=1)
    e0 = r[:, 1] - r[:, 0]
    e1 = r[:, 2] - r[:, 1]
    w = np.hypot(e0[:, 0], e0[:, 1])
    h = np.hypot(e1[:, 0], e1[:, 1])
    theta = wrap_angle(np.arctan2(-e0[:, 1], e0[:, 0]))
    return np.stack([centre[:, 0], centre[:, 1], w, h, theta], axis=-1)


def validate_grasps(grasps, *, where: str = "grasps") -> np.ndarray:
    """Check an (N, 5) grasp array: finite values, positive w and h. Raises ValueError naming
    ``where`` and the first bad row; returns the array as float64."""
    g = np.asarray(grasps, dtype=np.float64)
    if g.ndim != 2 or g.shape[1] != 5:
        raise ValueError(f"{where}: expected an (N, 5) grasp array, got shape {g.shape}")
    bad = ~np.isfinite(g).all(axis=1)
    if bad.any():
        raise ValueError(f"{where}: grasp {int(np.argmax(bad))} has a non-finite value")
    bad = (g[:, 2] <= 0) | (g[:, 3] <= 0)
    if bad.any():
        raise ValueError(f"{where}: grasp {int(np.argmax(bad))} has a non-positive w or h")
    return g


def transform_grasps(grasps, matrix) -> np.ndarray:
    """Apply a 2x3 affine pixel transform (as used by ``cv2.warpAffine``) to (N, 5) grasps.

    The corners are transformed and converted back, so rotations, uniform scalings, shifts and
    flips are exact; a non-uniform scaling yields the transformed corners' rectangle fit.
    """
    m = np.asarray(matrix, dtype=np.float64).reshape(2, 3)
    rects = grasps_to_rectangles(grasps)
    moved = rects @ m[:, :2].T + m[:, 2]
    if np.linalg.det(m[:, :2]) < 0:  # a flip reverses corner order; keep edge 0->1 = closing
        moved = moved[:, [1, 0, 3, 2]]
    return rectangles_to_grasps(moved)


def angle_to_bin(theta, n_bins: int) -> np.ndarray:
    """Angles (radians) -> bin indices in ``[0, n_bins)`` over ``[-pi/2, pi/2)`` (int32)."""
    t = wrap_angle(theta)
    k = np.floor((t + np.pi / 2) / (np.pi / n_bins)).astype(np.int64)
    return np.clip(k, 0, n_bins - 1).astype(np.int32)


def bin_to_angle(k, n_bins: int) -> np.ndarray:
    """Bin indices -> representative angles (bin centres, radians)."""
    return -np.pi / 2 + (np.asarray(k, np.float64) + 0.5) * (np.pi / n_bins)


def grasp_polygons(grasps) -> np.ndarray:
    """(N, 5) grasps -> object array of N shapely Polygons."""
    return shapely.polygons(grasps_to_rectangles(grasps))


def iou_matrix(grasps_a, grasps_b) -> np.ndarray:
    """Exact polygon IoU (Jaccard index) between every pair: (Na, 5), (Nb, 5) -> (Na, Nb)."""
    pa = grasp_polygons(grasps_a)
    pb = grasp_polygons(grasps_b)
    if len(pa) == 0 or len(pb) == 0:
        return np.zeros((len(pa), len(pb)))
    inter = shapely.area(shapely.intersection(pa[:, None], pb[None, :]))
    union = shapely.area(pa)[:, None] + shapely.area(pb)[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)


def iou(grasp_a, grasp_b) -> float:
    """Exact polygon IoU of two single grasps ``[x, y, w, h, theta]``."""
    return float(iou_matrix(np.reshape(grasp_a, (1, 5)), np.reshape(grasp_b, (1, 5)))[0, 0])


def weighted_mean_grasp(grasps, weights) -> np.ndarray:
    """(N, 5) grasps, (N,) weights >= 0 (not all 0) -> their weighted mean ``[x, y, w, h,
    theta]``: centre and size arithmetically, theta as the circular mean of ``2 theta``
    (theta is defined mod pi), wrapped to ``[-pi/2, pi/2)``."""
    g = np.asarray(grasps, np.float64).reshape(-1, 5)
    w = np.asarray(weights, np.float64).reshape(-1)
    if len(g) == 0 or len(w) != len(g) or np.any(w < 0) or w.sum() <= 0:
        raise ValueError(f"weighted_mean_grasp: need N >= 1 grasps and N weights >= 0 with a "
                         f"positive sum, got {g.shape} grasps and weights {w[:4]}...")
    w = w / w.sum()
    two = 2.0 * g[:, 4]
    theta = 0.5 * np.arctan2(np.sum(w * np.sin(two)), np.sum(w * np.cos(two)))
    return np.concatenate([w @ g[:, :4], [wrap_angle(theta)]])
