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

IoU is exact polygon IoU, never rasterised: each pair's intersection is clipped in NumPy, all
pairs at once (:func:`intersection_area`; tests check it against shapely to 1e-9).
"""

from __future__ import annotations

import functools

import numpy as np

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
    """(N, 5) grasps -> object array of N shapely Polygons (for tests and drawing; IoU does
    not use them)."""
    # here, not at the top: importing shapely takes about 0.2 s, and only polygon users pay it
    import shapely

    return shapely.polygons(grasps_to_rectangles(grasps))


#: Intersections smaller than this fraction of the smaller rectangle's area are rounding
#: (rectangles that touch along an edge or at a corner), and count as 0, as shapely gives.
TOUCH_AREA = 1e-12
#: Corner signs along the closing (u) and jaw (v) directions, in the order of
#: :func:`grasps_to_rectangles`; the next corner of each.
_CORNER_U = np.array([-1.0, 1.0, 1.0, -1.0])
_CORNER_V = np.array([-1.0, -1.0, 1.0, 1.0])
_NEXT_CORNER = np.array([1, 2, 3, 0])


def _in_frame_of(a: np.ndarray, b: np.ndarray):
    """B's centre ``(cx, cy)`` and angle ``phi`` in A's frame (A's centre, A's closing and jaw
    directions as the axes; there A is the box ``|x| <= w/2, |y| <= h/2``), each (...)."""
    cos_a, sin_a = np.cos(a[..., 4]), np.sin(a[..., 4])
    dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    return dx * cos_a - dy * sin_a, dx * sin_a + dy * cos_a, b[..., 4] - a[..., 4]


def _corners_in_frame_of(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """B's corners (..., 4) x and (..., 4) y in A's frame (:func:`_in_frame_of`)."""
    cx, cy, phi = _in_frame_of(a, b)
    cos_p, sin_p = np.cos(phi) / 2, np.sin(phi) / 2
    ux, uy = (cos_p * b[..., 2])[..., None], (-sin_p * b[..., 2])[..., None]  # half closing edge
    vx, vy = (sin_p * b[..., 3])[..., None], (cos_p * b[..., 3])[..., None]  # half jaw edge
    return (cx[..., None] + ux * _CORNER_U + vx * _CORNER_V,
            cy[..., None] + uy * _CORNER_U + vy * _CORNER_V)


def intersection_area(grasps_a, grasps_b) -> np.ndarray:
    """Exact intersection areas (px^2) of grasp rectangles paired elementwise: (..., 5) and
    (..., 5), broadcast -> (...) float64.

    B is written in A's frame, where A is the box ``|x| <= X, |y| <= Y``, and projected onto
    that box: each edge gets its crossings of the box's four lines inserted (5 points per edge,
    in order along it), then every point is clamped to the box. Projection onto a convex set
    keeps the winding number of every point inside it, so the clamped polygon's shoelace area is
    the area of B inside A; coordinates relative to A's centre keep tiny rectangles exact. An
    area under ``TOUCH_AREA`` of the smaller rectangle's is the rounding of a touch: 0."""
    a, b = np.broadcast_arrays(np.asarray(grasps_a, np.float64), np.asarray(grasps_b, np.float64))
    px, py = _corners_in_frame_of(a, b)  # (..., 4) each
    ex, ey = px[..., _NEXT_CORNER] - px, py[..., _NEXT_CORNER] - py  # edge vectors
    half_x, half_y = np.abs(a[..., 2:3]) / 2, np.abs(a[..., 3:4]) / 2  # (..., 1)
    ex_safe = np.where(ex == 0, 1e-300, ex)  # no crossing: t goes to 0 or 1, a repeated corner
    ey_safe = np.where(ey == 0, 1e-300, ey)
    t = np.stack([(-half_x - px) / ex_safe, (half_x - px) / ex_safe,
                  (-half_y - py) / ey_safe, (half_y - py) / ey_safe], axis=-1)
    t = np.clip(np.sort(t, axis=-1), 0.0, 1.0)  # (..., 4 edges, 4 crossings) along each edge
    x = np.concatenate([px[..., None], px[..., None] + t * ex[..., None]], axis=-1)
    y = np.concatenate([py[..., None], py[..., None] + t * ey[..., None]], axis=-1)
    x = np.clip(x.reshape(*x.shape[:-2], 20), -half_x, half_x)  # (..., 20) the path, projected
    y = np.clip(y.reshape(*y.shape[:-2], 20), -half_y, half_y)
    x, y = x - x[..., :1], y - y[..., :1]  # from the path's first point: small terms
    area = np.abs(np.sum(x * np.roll(y, -1, axis=-1) - np.roll(x, -1, axis=-1) * y, axis=-1)) / 2
    smaller = np.minimum(np.abs(a[..., 2] * a[..., 3]), np.abs(b[..., 2] * b[..., 3]))
    return np.where(area > TOUCH_AREA * smaller, area, 0.0)


def paired_iou(grasps_a, grasps_b) -> np.ndarray:
    """Exact IoU (Jaccard index) of grasps paired elementwise: (..., 5), (..., 5) broadcast ->
    (...); 0 where the union has no area."""
    a = np.asarray(grasps_a, np.float64)
    b = np.asarray(grasps_b, np.float64)
    inter = intersection_area(a, b)
    union = np.abs(a[..., 2] * a[..., 3]) + np.abs(b[..., 2] * b[..., 3]) - inter
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)


def iou_upper_bound(grasps_a, grasps_b) -> np.ndarray:
    """An upper bound of :func:`paired_iou`, cheaper than it: (..., 5), (..., 5) -> (...). The
    intersection is bounded by A's box overlapping B's bounding box in A's frame; 0 proves
    that the IoU is 0, a bound <= t that it is <= t."""
    a, b = np.broadcast_arrays(np.asarray(grasps_a, np.float64), np.asarray(grasps_b, np.float64))
    cx, cy, phi = _in_frame_of(a, b)
    cos_p, sin_p = np.abs(np.cos(phi)) / 2, np.abs(np.sin(phi)) / 2
    bw, bh = np.abs(b[..., 2]), np.abs(b[..., 3])
    reach_x, reach_y = cos_p * bw + sin_p * bh, sin_p * bw + cos_p * bh  # B's half extents
    half_x, half_y = np.abs(a[..., 2]) / 2, np.abs(a[..., 3]) / 2
    over_x = np.minimum(half_x, cx + reach_x) - np.maximum(-half_x, cx - reach_x)
    over_y = np.minimum(half_y, cy + reach_y) - np.maximum(-half_y, cy - reach_y)
    area_a, area_b = np.abs(a[..., 2] * a[..., 3]), bw * bh
    inter = np.minimum(np.maximum(over_x, 0) * np.maximum(over_y, 0), np.minimum(area_a, area_b))
    union = area_a + area_b - inter
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)


@functools.lru_cache(maxsize=8)
def _strictly_upper(n: int) -> np.ndarray:
    """(n, n) bool, True above the diagonal (read-only: shared between calls)."""
    mask = np.triu(np.ones((n, n), bool), 1)
    mask.flags.writeable = False
    return mask


def pairs_may_exceed(grasps, threshold: float, groups=None) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs ``(first, later)``, ``first < later``, of the (N, 5) grasps whose IoU may
    exceed ``threshold``; every other pair's IoU provably does not. ``groups``: an optional
    (N,) label; only pairs within one label count. Cheap tests first, on all pairs at once:
    the circumscribed circles meet, the area ratio (an IoU is at most the smaller area over
    the larger) and then :func:`iou_upper_bound`. Returns two (P,) int64 arrays."""
    g = np.asarray(grasps, np.float64).reshape(-1, 5)
    x, y, w, h = g[:, 0], g[:, 1], np.abs(g[:, 2]), np.abs(g[:, 3])
    mask = _strictly_upper(len(g))  # (N, N): first < later
    if groups is not None:
        labels = np.asarray(groups).reshape(-1)
        mask = mask & (labels[:, None] == labels[None, :])
    if threshold < 0:  # every IoU (>= 0) exceeds it
        return np.nonzero(mask)
    reach, area = np.hypot(w, h) / 2, w * h
    dx, dy, both = x[:, None] - x, y[:, None] - y, reach[:, None] + reach
    mask = mask & (dx * dx + dy * dy <= both * both)  # the circumscribed circles meet
    small, large = np.minimum(area[:, None], area), np.maximum(area[:, None], area)
    first, later = np.nonzero(mask & (small > threshold * large))
    maybe = iou_upper_bound(g[first], g[later]) > threshold
    return first[maybe], later[maybe]


def iou_matrix(grasps_a, grasps_b) -> np.ndarray:
    """Exact polygon IoU (Jaccard index) between every pair: (Na, 5), (Nb, 5) -> (Na, Nb).
    All pairs at once; those whose :func:`iou_upper_bound` is 0 are 0 without clipping."""
    a = np.asarray(grasps_a, np.float64).reshape(-1, 5)
    b = np.asarray(grasps_b, np.float64).reshape(-1, 5)
    out = np.zeros((len(a), len(b)))
    rows, cols = np.nonzero(iou_upper_bound(a[:, None], b[None, :]) > 0)
    out[rows, cols] = paired_iou(a[rows], b[cols])
    return out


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
