"""Box quality in the grasp's own frame: the IoU-aware confidence target and the size term.

The grasp metric compares rotated rectangles. When the predicted angle equals the ground
truth's, rotating both rectangles by ``-theta_gt`` makes them axis-aligned with the centre
offset ``R(-theta_gt) (p - g)``: :func:`grasp_frame` returns that pair, and :func:`aligned_iou`
of it is then the exact rotated IoU (the angle head is judged separately). All pure jnp.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from graspformer_jax.geometry import RECTANGLE_ANGLE_DEG, bin_to_angle

EPS = 1e-7


def grasp_frame(pred_xywh, grasp):
    """Boxes in the ground-truth grasp's frame: pred (..., 4) ``(x, y, w, h)`` and grasp (..., 5)
    ``(x, y, w, h, theta)`` (theta counter-clockwise on screen, image rows grow downwards) ->
    ``(pred', gt')`` (..., 4) with gt' centred at 0 and its ``w`` along the first axis."""
    theta = grasp[..., 4]
    dx = pred_xywh[..., 0] - grasp[..., 0]
    dy = pred_xywh[..., 1] - grasp[..., 1]
    cos, sin = jnp.cos(theta), jnp.sin(theta)
    # unit vector of w on screen: (cos, -sin) in (x, y) pixels; of h: (sin, cos)
    along_w = dx * cos - dy * sin
    along_h = dx * sin + dy * cos
    pred = jnp.stack([along_w, along_h, pred_xywh[..., 2], pred_xywh[..., 3]], axis=-1)
    zeros = jnp.zeros_like(along_w)
    gt = jnp.stack([zeros, zeros, grasp[..., 2], grasp[..., 3]], axis=-1)
    return pred, gt


def aligned_iou(a_xywh, b_xywh, eps: float = EPS):
    """IoU of axis-aligned boxes given as centre and size, (..., 4) -> (...)."""
    ax1, ax2 = a_xywh[..., 0] - a_xywh[..., 2] / 2, a_xywh[..., 0] + a_xywh[..., 2] / 2
    ay1, ay2 = a_xywh[..., 1] - a_xywh[..., 3] / 2, a_xywh[..., 1] + a_xywh[..., 3] / 2
    bx1, bx2 = b_xywh[..., 0] - b_xywh[..., 2] / 2, b_xywh[..., 0] + b_xywh[..., 2] / 2
    by1, by2 = b_xywh[..., 1] - b_xywh[..., 3] / 2, b_xywh[..., 1] + b_xywh[..., 3] / 2
    iw = jnp.maximum(jnp.minimum(ax2, bx2) - jnp.maximum(ax1, bx1), 0.0)
    ih = jnp.maximum(jnp.minimum(ay2, by2) - jnp.maximum(ay1, by1), 0.0)
    inter = iw * ih
    union = a_xywh[..., 2] * a_xywh[..., 3] + b_xywh[..., 2] * b_xywh[..., 3] - inter
    return inter / (union + eps)


def log_size_l1(pred_xywh, gt_xywh, eps: float = EPS):
    """``|log(w / w_gt)| + |log(h / h_gt)|`` (..., 4) -> (...): scale-free size error."""
    ratio = (pred_xywh[..., 2:4] + eps) / (gt_xywh[..., 2:4] + eps)
    return jnp.sum(jnp.abs(jnp.log(ratio)), axis=-1)


def angle_hit_probability(angle_logits, angle_bin, tolerance_deg: float = RECTANGLE_ANGLE_DEG):
    """Softmax mass of the bins whose centre is within ``tolerance_deg`` of the target bin's
    centre (circular over 180 deg): (..., n) logits, (...) int bins -> (...)."""
    n = angle_logits.shape[-1]
    p = jax.nn.softmax(angle_logits.astype(jnp.float32), axis=-1)
    k = jnp.arange(n)
    steps = jnp.abs(k - angle_bin[..., None]) % n
    steps = jnp.minimum(steps, n - steps)
    near = steps * (180.0 / n) < tolerance_deg - 1e-6
    return jnp.sum(jnp.where(near, p, 0.0), axis=-1)


def best_iou_any_grasp(pred_xywh, angle_logits, image_grasps, image_real,
                       tolerance_deg: float = RECTANGLE_ANGLE_DEG):
    """The rectangle metric's question asked of every cell: the largest grasp-frame IoU of the
    decoded box over the image's labelled grasps whose angle is within ``tolerance_deg`` of the
    cell's predicted angle (its best bin's centre); 0 when none is. pred_xywh (B, h, w, 4),
    angle_logits (B, h, w, n), image_grasps (B, G, 5), image_real (B, G) 1 for real rows
    -> (B, h, w)."""
    n = angle_logits.shape[-1]
    centres = jnp.asarray(bin_to_angle(np.arange(n), n), jnp.float32)
    theta = centres[jnp.argmax(angle_logits, axis=-1)]
    grasps = image_grasps[:, None, None, :, :]  # (B, 1, 1, G, 5)
    cells = pred_xywh.shape[:-1] + image_grasps.shape[1:2]  # (B, h, w, G)
    pred, gt = grasp_frame(jnp.broadcast_to(pred_xywh[..., None, :], cells + (4,)),
                           jnp.broadcast_to(grasps, cells + (5,)))
    iou = aligned_iou(pred, gt)  # (B, h, w, G)
    diff = jnp.abs(jnp.mod(theta[..., None] - grasps[..., 4] + jnp.pi / 2, jnp.pi) - jnp.pi / 2)
    near = diff < jnp.deg2rad(tolerance_deg)
    usable = near & (image_real[:, None, None, :] > 0)
    return jnp.max(jnp.where(usable, iou, 0.0), axis=-1, initial=0.0)


def quality_target(pred_xywh, grasp, angle_logits, angle_bin, mode: str, image_grasps=None,
                   image_real=None):
    """The confidence target of positive cells (stop-gradient): ``"iou"`` the grasp-frame IoU
    of the decoded box with its assigned grasp, ``"iou_angle"`` that times the angle head's
    probability of an angle within 30 deg (the rectangle metric's tolerance), ``"iou_any"``
    :func:`best_iou_any_grasp` over the image's grasps (``image_grasps``, ``image_real``)."""
    if mode == "iou_any":
        if image_grasps is None or image_real is None:
            raise ValueError("conf_target='iou_any' needs the image's grasps in the targets")
        q = best_iou_any_grasp(pred_xywh, angle_logits, image_grasps, image_real)
        return jax.lax.stop_gradient(jnp.clip(q, 0.0, 1.0))
    pred, gt = grasp_frame(pred_xywh, grasp)
    q = aligned_iou(pred, gt)
    if mode == "iou_angle":
        q = q * angle_hit_probability(angle_logits, angle_bin)
    return jax.lax.stop_gradient(jnp.clip(q, 0.0, 1.0))

