"""Losses of the grasp detector: CIoU on the box, cross-entropies, confidence, weighted total.

All functions are pure jnp and run inside the jitted train step (see docs/objective.md).
"""

from __future__ import annotations

import functools
import math
import operator

import jax
import jax.numpy as jnp
import optax

from graspformer_jax.configs import LOSS_TERMS, ObjectiveConfig
from graspformer_jax.models.head import decode_box
from graspformer_jax.models.levels import level_stride
from graspformer_jax.objective import quality

EPS = 1e-7


def ciou_loss(pred_xywh, gt_xywh, eps: float = EPS):
    """Complete-IoU loss of axis-aligned boxes ``(x, y, w, h)`` (centre, size), (..., 4) -> (...).

    ``1 - IoU + rho^2 / c^2 + alpha * v`` with ``rho`` the centre distance, ``c`` the diagonal
    of the smallest enclosing box, ``v = 4 / pi^2 (atan(w_gt / h_gt) - atan(w / h))^2`` and
    ``alpha = v / ((1 - IoU) + v)`` treated as a constant (stop-gradient), as in the CIoU
    paper's reference code. ``eps`` keeps every term and its gradient finite as w or h -> 0.
    """
    pred_xywh = jnp.asarray(pred_xywh)
    gt_xywh = jnp.asarray(gt_xywh)
    px, py, pw, ph = (pred_xywh[..., i] for i in range(4))
    gx, gy, gw, gh = (gt_xywh[..., i] for i in range(4))
    p_x1, p_x2, p_y1, p_y2 = px - pw / 2, px + pw / 2, py - ph / 2, py + ph / 2
    g_x1, g_x2, g_y1, g_y2 = gx - gw / 2, gx + gw / 2, gy - gh / 2, gy + gh / 2
    inter_w = jnp.maximum(jnp.minimum(p_x2, g_x2) - jnp.maximum(p_x1, g_x1), 0.0)
    inter_h = jnp.maximum(jnp.minimum(p_y2, g_y2) - jnp.maximum(p_y1, g_y1), 0.0)
    inter = inter_w * inter_h
    union = pw * ph + gw * gh - inter + eps
    iou = inter / union
    enclose_w = jnp.maximum(p_x2, g_x2) - jnp.minimum(p_x1, g_x1)
    enclose_h = jnp.maximum(p_y2, g_y2) - jnp.minimum(p_y1, g_y1)
    c2 = enclose_w**2 + enclose_h**2 + eps
    rho2 = (px - gx) ** 2 + (py - gy) ** 2
    v = (4.0 / math.pi**2) * (jnp.arctan(gw / (gh + eps)) - jnp.arctan(pw / (ph + eps))) ** 2
    alpha = jax.lax.stop_gradient(v / (1.0 - iou + v + eps))
    return 1.0 - iou + rho2 / c2 + alpha * v


def softmax_ce(logits, labels, label_smoothing: float = 0.0):
    """Softmax cross-entropy, (..., K) logits and (...) int labels -> (...) nats."""
    if label_smoothing <= 0.0:
        return optax.softmax_cross_entropy_with_integer_labels(logits, labels)
    k = logits.shape[-1]
    onehot = jax.nn.one_hot(labels, k, dtype=logits.dtype)
    soft = onehot * (1.0 - label_smoothing) + label_smoothing / k
    return optax.softmax_cross_entropy(logits, soft)


def confidence_loss(logits, target, cfg: ObjectiveConfig, positive=None):
    """Per-cell confidence loss, (...) logits and (...) targets in [0, 1] -> (...).
    ``positive`` (default: ``target``) marks the cells weighted by ``pos_conf_weight``."""
    positive = target if positive is None else positive
    if cfg.conf_loss == "focal":
        per_cell = optax.sigmoid_focal_loss(
            logits, target, alpha=cfg.focal_alpha, gamma=cfg.focal_gamma
        )
    else:
        per_cell = optax.sigmoid_binary_cross_entropy(logits, target)
    return per_cell * jnp.where(positive > 0, cfg.pos_conf_weight, 1.0)


def level_box_terms(pred_xywh, tgt, angle_logits, cfg: ObjectiveConfig):
    """Per-cell ``(CIoU, size, confidence target)`` of one level (see ObjectiveConfig's
    ``box_frame``, ``size_weight``, ``conf_target``); negative cells get harmless dummy
    boxes so that no NaN leaks through the masks."""
    pos = tgt.positive
    is_pos = pos[..., None] > 0
    gt_xywh = jnp.where(is_pos, tgt.box, jnp.asarray([0.0, 0.0, 1.0, 1.0]))
    grasp = tgt.grasp if tgt.grasp is not None else jnp.concatenate(
        [tgt.box, jnp.zeros_like(tgt.box[..., :1])], axis=-1)
    grasp = jnp.where(is_pos, grasp, jnp.asarray([0.0, 0.0, 1.0, 1.0, 0.0]))
    if cfg.box_frame == "grasp":
        frame = jnp.concatenate([gt_xywh, grasp[..., 4:]], axis=-1)
        box = ciou_loss(*quality.grasp_frame(pred_xywh, frame))
    else:
        box = ciou_loss(pred_xywh, gt_xywh)
    size = quality.log_size_l1(pred_xywh, gt_xywh)
    if cfg.conf_target == "binary":
        target = pos
    else:
        target = pos * quality.quality_target(pred_xywh, grasp, angle_logits, tgt.angle_bin,
                                              cfg.conf_target, tgt.image_grasps,
                                              tgt.image_real)
    return box, size, target


def level_losses(out, tgt, stride: int, cfg: ObjectiveConfig, anchor_scale: float,
                 decode_fn=decode_box) -> dict[str, jax.Array]:
    """Summed (unnormalised) loss terms of one level, and its counts ``n_pos`` (positive cells)
    and ``conf_cells`` (cells counted by the confidence loss; a hard-negative cell counts once,
    its confidence term ``hard_negative_weight`` times)."""
    pos = tgt.positive
    pred_xywh = decode_fn(out.box, stride, anchor_scale * stride)
    box, size, conf_target = level_box_terms(pred_xywh, tgt, out.angle, cfg)
    angle_ce = softmax_ce(out.angle, tgt.angle_bin, cfg.angle_label_smoothing)
    conf = confidence_loss(out.confidence, conf_target, cfg, positive=pos)
    conf_weight = tgt.cell_weight
    if tgt.hard_negative is not None:
        conf_weight = conf_weight + (cfg.hard_negative_weight - 1.0) * tgt.hard_negative
    return {
        "box": jnp.sum(box * pos),
        "angle": jnp.sum(angle_ce * pos),
        "class": jnp.sum(softmax_ce(out.category, tgt.category) * pos),
        "conf": jnp.sum(conf * conf_weight),
        "size": jnp.sum(size * pos),
        "n_pos": jnp.sum(pos),
        "conf_cells": jnp.sum(tgt.cell_weight),
    }


def loss_normalizers(n_pos, conf_cells, cfg: ObjectiveConfig) -> dict[str, jax.Array]:
    """Each term's denominator: box, angle, class and size divide by the positive cells, conf by the
    counted cells (``conf_normalizer="cells"``) or the positive cells; never by less than 1."""
    pos_norm = jnp.maximum(n_pos, 1.0)
    conf_norm = pos_norm if cfg.conf_normalizer == "positives" else jnp.maximum(conf_cells, 1.0)
    return {"box": pos_norm, "angle": pos_norm, "class": pos_norm, "conf": conf_norm,
            "size": pos_norm}


def total_loss(outputs, targets, cfg: ObjectiveConfig, *, anchor_scale: float,
               decode_fn=decode_box, normalizers=None):
    """Weighted training loss over all levels.

    outputs: {"s8": GraspHeadOutput, ...} (confidence (B, h, w), box (B, h, w, 4) raw,
    angle (B, h, w, n_bins), category (B, h, w, n_classes) logits).
    targets: {"s8": LevelTargets, ...} from ``assign_targets`` with the same keys.
    decode_fn(raw, stride, anchor) -> (B, h, w, 4) pixel xywh (``models.head.decode_box``).
    normalizers: the terms' denominators (:func:`loss_normalizers`); None: this batch's. A
    micro-batch passes the whole batch's, so that its gradients add up to the batch's.
    Returns (loss, terms) where terms has the ``LOSS_TERMS`` "box", "angle", "class", "conf",
    "size" (each normalised), "total" (= loss = the weighted sum of the terms) and "n_pos".
    """
    if set(outputs) != set(targets):
        raise ValueError(
            f"total_loss: output levels {sorted(outputs)} != target levels {sorted(targets)}"
        )
    sums = dict.fromkeys((*LOSS_TERMS, "n_pos", "conf_cells"), 0.0)
    for name in sorted(outputs):
        level = level_losses(outputs[name], targets[name], level_stride(name), cfg,
                             anchor_scale, decode_fn)
        sums = {k: sums[k] + level[k] for k in sums}
    if normalizers is None:
        normalizers = loss_normalizers(sums["n_pos"], sums["conf_cells"], cfg)
    terms = {t: sums[t] / normalizers[t] for t in LOSS_TERMS}
    loss = functools.reduce(operator.add, [cfg.weight(t) * terms[t] for t in LOSS_TERMS])
    return loss, {**terms, "total": loss, "n_pos": sums["n_pos"]}
