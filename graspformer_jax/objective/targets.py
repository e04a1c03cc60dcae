"""Ground-truth grasps -> per-cell targets of the three head levels (pure jnp, fixed shapes).

Runs inside the jitted train step. The rules are documented in docs/objective.md:

* Level: with ``level_assignment="size"`` a grasp belongs to the level whose anchor
  ``anchor_scale * stride`` is nearest to ``sqrt(w * h)`` in log scale; with ``"all"`` to every
  level.
* Cells: a cell is positive when it holds the centre of a grasp of its level
  (``floor(x / stride)``, ``floor(y / stride)``) or when the Chebyshev distance (in cells) from its
  centre to such a grasp centre is below ``cfg.pos_radius``.
* Collisions: a positive cell takes, among the grasps within the radius, the one whose centre is
  nearest (Euclidean) to the cell centre; exact ties go to the lowest grasp index.
* Box: the assigned grasp's ``(x, y, w, h)``; with ``cfg.clip_box_centre`` the centre is moved
  to the nearest point of the cell (inset by ``cfg.box_centre_margin`` cells).
* Angle: ``angle_to_bin`` of ``geometry`` (bins over ``[-pi/2, pi/2)``), the same formula in jnp.
* Hard negatives (optional, Cornell ``cneg`` rectangles): a cell that is neither positive nor
  ignored is a hard negative when a negative rectangle of its level would claim it by the
  positive rule above (its centre's cell, or within ``pos_radius``).
"""

from __future__ import annotations

import math

import flax.struct
import jax.numpy as jnp

from graspformer_jax.configs import ObjectiveConfig
from graspformer_jax.models.levels import STRIDES, level_name


@flax.struct.dataclass
class LevelTargets:
    """Targets of one level of h x w cells (B images).

    positive: (B, h, w) float32, 1 where the cell predicts a grasp.
    cell_weight: (B, h, w) float32, weight of the cell in the confidence loss (0 for ignored
        cells and for invalid images, else 1).
    box: (B, h, w, 4) float32 target ``(x, y, w, h)`` in input-image pixels (0 where negative).
    angle_bin: (B, h, w) int32 angle bin of the assigned grasp (0 where negative).
    category: (B, h, w) int32 class of the assigned grasp (0 where negative).
    grasp_index: (B, h, w) int32 index of the assigned grasp in the batch row, -1 where negative.
    grasp: (B, h, w, 5) float32 the assigned grasp ``(x, y, w, h, theta)`` as labelled (its
        centre never clipped; 0 where negative), for the grasp-frame box terms; None when a
        caller builds targets by hand without it.
    hard_negative: (B, h, w) float32, 1 on counted negative cells claimed by a negative
        rectangle (weighted by ``hard_negative_weight`` in the confidence loss); None without
        negatives.
    image_grasps: (B, G, 5) float32 every labelled grasp of the image, whatever its level (the
        ``conf_target="iou_any"`` target asks about all of them); None when built by hand.
    image_real: (B, G) float32, 1 for the real rows of ``image_grasps``.
    """

    positive: jnp.ndarray
    cell_weight: jnp.ndarray
    box: jnp.ndarray
    angle_bin: jnp.ndarray
    category: jnp.ndarray
    grasp_index: jnp.ndarray
    grasp: jnp.ndarray | None = None
    hard_negative: jnp.ndarray | None = None
    image_grasps: jnp.ndarray | None = None
    image_real: jnp.ndarray | None = None


def angle_to_bin_jnp(theta, n_bins: int):
    """jnp twin of ``geometry.angle_to_bin``: radians -> int32 bins over ``[-pi/2, pi/2)``."""
    theta = jnp.asarray(theta, jnp.float32)
    wrapped = jnp.mod(theta + math.pi / 2, math.pi) - math.pi / 2
    wrapped = jnp.where(wrapped >= math.pi / 2, wrapped - math.pi, wrapped)
    k = jnp.floor((wrapped + math.pi / 2) / (math.pi / n_bins))
    return jnp.clip(k, 0, n_bins - 1).astype(jnp.int32)


def assign_levels(grasps, strides, anchor_scale: float, mode: str):
    """(B, G, 5) grasps -> (B, G, L) bool: which levels each grasp is assigned to."""
    n_levels = len(strides)
    if mode == "all":
        return jnp.ones(grasps.shape[:2] + (n_levels,), bool)
    anchors = jnp.asarray([anchor_scale * s for s in strides], jnp.float32)
    size = jnp.sqrt(jnp.maximum(grasps[..., 2] * grasps[..., 3], 1e-6))
    gap = jnp.abs(jnp.log(size[..., None]) - jnp.log(anchors))  # (B, G, L)
    best = jnp.argmin(gap, axis=-1)
    return best[..., None] == jnp.arange(n_levels)


def _claims(centres, usable, image_hw, stride, radius):
    """Cells claimed by rectangle centres: (B, G, >=2) centres (x, y) px, usable (B, G) bool ->
    ``(inside, dx, dy, cheb)``: (B, h, w, G) bool claim (the centre's cell, or Chebyshev
    distance < ``radius`` cells, usable only), the offsets in cells ((B, 1, w, G), (B, h, 1, G))
    and the Chebyshev distance (B, h, w, G)."""
    rows, cols = image_hw[0] // stride, image_hw[1] // stride
    cy = (jnp.arange(rows, dtype=jnp.float32) + 0.5) * stride
    cx = (jnp.arange(cols, dtype=jnp.float32) + 0.5) * stride
    gx = centres[:, None, None, :, 0]  # (B, 1, 1, G)
    gy = centres[:, None, None, :, 1]
    dx = (gx - cx[None, None, :, None]) / stride  # (B, 1, w, G)
    dy = (gy - cy[None, :, None, None]) / stride  # (B, h, 1, G)
    cheb = jnp.maximum(jnp.abs(dx), jnp.abs(dy))  # (B, h, w, G)
    own_col = jnp.floor(gx / stride) == jnp.arange(cols)[None, None, :, None]
    own_row = jnp.floor(gy / stride) == jnp.arange(rows)[None, :, None, None]
    inside = usable[:, None, None, :] & ((cheb < radius) | (own_col & own_row))
    return inside, dx, dy, cheb


def _level_targets(grasps, classes, usable, valid, image_hw, stride, n_angle_bins, cfg,
                   negatives=None):
    """Targets of one level. usable: (B, G) bool, grasps that may claim a cell of this level;
    negatives: optional ``(rects (B, K, 5), usable (B, K) bool)`` of this level."""
    rows, cols = image_hw[0] // stride, image_hw[1] // stride
    inside, dx, dy, cheb = _claims(grasps, usable, image_hw, stride, cfg.pos_radius)
    usable = usable[:, None, None, :]
    dist2 = jnp.where(inside, dx * dx + dy * dy, jnp.inf)
    nearest = jnp.argmin(dist2, axis=-1).astype(jnp.int32)  # first index on ties
    positive = inside.any(axis=-1)
    cheb_usable = jnp.where(usable, cheb, jnp.inf).min(axis=-1)
    ignored = (~positive) & (cheb_usable < cfg.ignore_radius)

    b_idx = jnp.arange(grasps.shape[0])[:, None, None]
    chosen = grasps[b_idx, nearest]  # (B, h, w, 5)
    pos_f = positive.astype(jnp.float32)
    box = chosen[..., :4]
    if cfg.clip_box_centre:
        m = cfg.box_centre_margin
        col = jnp.arange(cols, dtype=jnp.float32)[None, None, :]
        row = jnp.arange(rows, dtype=jnp.float32)[None, :, None]
        bx = jnp.clip(box[..., 0], (col + m) * stride, (col + 1 - m) * stride)
        by = jnp.clip(box[..., 1], (row + m) * stride, (row + 1 - m) * stride)
        box = jnp.concatenate([bx[..., None], by[..., None], box[..., 2:]], axis=-1)
    box = box * pos_f[..., None]
    angle_bin = jnp.where(positive, angle_to_bin_jnp(chosen[..., 4], n_angle_bins), 0)
    category = jnp.where(positive, classes[b_idx, nearest], 0).astype(jnp.int32)
    grasp_index = jnp.where(positive, nearest, -1)
    valid_f = valid.astype(jnp.float32)[:, None, None]
    cell_weight = (1.0 - ignored.astype(jnp.float32)) * valid_f
    hard_negative = None
    if negatives is not None:
        claimed = _claims(negatives[0], negatives[1], image_hw, stride, cfg.pos_radius)[0]
        hard_negative = (claimed.any(axis=-1) & ~positive).astype(jnp.float32) * cell_weight
    return LevelTargets(
        positive=pos_f * valid_f,
        cell_weight=cell_weight,
        box=box,
        angle_bin=angle_bin.astype(jnp.int32),
        category=category,
        grasp_index=grasp_index.astype(jnp.int32),
        grasp=chosen * pos_f[..., None],
        hard_negative=hard_negative,
    )


def _real_rows(rects, count, valid):
    """(B, G) bool: rows below ``count`` of valid images with ``w > 0`` and ``h > 0``."""
    rows = jnp.arange(rects.shape[1])[None, :] < count[:, None]
    return rows & valid[:, None] & (rects[..., 2] > 0) & (rects[..., 3] > 0)


def assign_targets(
    grasps,
    count,
    classes,
    *,
    image_size,
    strides=STRIDES,
    anchor_scale: float,
    n_angle_bins: int,
    cfg: ObjectiveConfig,
    valid=None,
    negatives=None,
) -> dict[str, LevelTargets]:
    """Assign padded ground-truth grasps to head cells.

    grasps: (B, G, 5) ``[x, y, w, h, theta]`` in input-image pixels, rows >= count are padding.
    count: (B,) number of valid grasps per image. classes: (B, G) int category per grasp.
    image_size: S or (H, W) of the model input (multiples of the largest stride).
    valid: optional (B,) bool; invalid images get no positives and zero confidence weight.
    negatives: optional ``(rects, neg_count)``, (B, K, 5) negative rectangles (rows >=
    neg_count padding) and (B,) counts; they mark ``hard_negative`` cells, assigned to levels
    by the same size rule.
    Returns {"s8": LevelTargets, ...} keyed by ``level_name(stride)``.
    """
    grasps = jnp.asarray(grasps, jnp.float32)
    classes = jnp.asarray(classes, jnp.int32)
    count = jnp.asarray(count, jnp.int32)
    if grasps.ndim != 3 or grasps.shape[-1] != 5:
        raise ValueError(f"assign_targets: grasps must be (B, G, 5), got {grasps.shape}")
    if classes.shape != grasps.shape[:2]:
        raise ValueError(
            f"assign_targets: classes {classes.shape} does not match grasps {grasps.shape[:2]}"
        )
    image_hw = (image_size, image_size) if isinstance(image_size, int) else tuple(image_size)
    for s in strides:
        if image_hw[0] % s or image_hw[1] % s:
            raise ValueError(f"assign_targets: image size {image_hw} is not a multiple of {s}")
    batch = grasps.shape[0]
    valid = jnp.ones((batch,), bool) if valid is None else jnp.asarray(valid, bool)
    real = _real_rows(grasps, count, valid)
    image_real = real.astype(jnp.float32)  # every level's iou_any target sees all grasps
    levels = assign_levels(grasps, strides, anchor_scale, cfg.level_assignment)
    neg_levels = neg_rects = neg_real = None
    if negatives is not None:
        neg_rects = jnp.asarray(negatives[0], jnp.float32)
        neg_count = jnp.asarray(negatives[1], jnp.int32)
        neg_real = _real_rows(neg_rects, neg_count, valid)
        neg_levels = assign_levels(neg_rects, strides, anchor_scale, cfg.level_assignment)
    return {
        level_name(s): _level_targets(
            grasps, classes, real & levels[..., i], valid, image_hw, s, n_angle_bins, cfg,
            None if negatives is None else (neg_rects, neg_real & neg_levels[..., i]),
        ).replace(image_grasps=grasps, image_real=image_real)
        for i, s in enumerate(strides)
    }
