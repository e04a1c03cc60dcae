"""The device part of decoding: head outputs -> the top-K candidate grasps per image and the
graspable-score heatmap (jnp, fixed shapes, jit-able; the exported inference function and the
ONNX graph include it). The host part (threshold, rotated NMS, ranking) is ``decode``.

Per cell the score is ``sigmoid(confidence)`` (times the best class probability when
``n_classes > 1``), the box comes from ``models.head.decode_box``, the angle from the best bin
optionally refined by a soft-argmax over that bin and its two neighbours (the bins are circular:
bin 0's left neighbour is bin ``n - 1``). The top-K cells over all levels are returned as
``grasps`` (B, K, 5), ``classes`` (B, K), ``scores`` (B, K). The refined angle lies in
``[-pi/2, pi/2]`` (the best bin has the largest weight, so the shift is at most half a bin); the
host part wraps ``+pi/2`` to ``-pi/2``.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from graspformer_jax.geometry import bin_to_angle
from graspformer_jax.models.head import decode_box
from graspformer_jax.models.levels import LEVELS, STRIDES, level_name


def _field(level_output, name: str):
    """A field of a GraspHeadOutput, or of a mapping with the same keys (exported outputs)."""
    if isinstance(level_output, Mapping):
        return level_output[name]
    return getattr(level_output, name)


def refine_angle_soft_argmax(angle_logits: jax.Array) -> jax.Array:
    """(..., n_bins) logits -> (...) angles in radians: the best bin's centre moved by
    ``sum_j p_j * j`` bin widths, ``p`` the softmax over the logits of bins ``k - 1, k, k + 1``
    (indices modulo ``n_bins``, so the ±90 deg wrap is handled). Result in ``[-pi/2, pi/2]``
    (the shift is at most half a bin), not wrapped."""
    n = angle_logits.shape[-1]
    centres = jnp.asarray(bin_to_angle(np.arange(n), n), jnp.float32)
    best = jnp.argmax(angle_logits, axis=-1)
    if n < 3:
        return centres[best]
    # Bins k - 1, k, k + 1 modulo n, by a select rather than a remainder (jax2onnx cannot
    # convert the remainder of a symbolic-batch array).
    neighbours = best[..., None] + jnp.arange(-1, 2)
    neighbours = jnp.where(neighbours < 0, neighbours + n,
                           jnp.where(neighbours >= n, neighbours - n, neighbours))
    local = jnp.take_along_axis(angle_logits, neighbours, axis=-1).astype(jnp.float32)
    p = jax.nn.softmax(local, axis=-1)
    offset = p[..., 2] - p[..., 0]  # sum_j p_j * j for j in (-1, 0, 1)
    return centres[best] + offset * (np.pi / n)


def best_bin_angle(angle_logits: jax.Array) -> jax.Array:
    """(..., n_bins) logits -> (...) the best bin's centre angle (radians)."""
    n = angle_logits.shape[-1]
    centres = jnp.asarray(bin_to_angle(np.arange(n), n), jnp.float32)
    return centres[jnp.argmax(angle_logits, axis=-1)]


def _level_cells(out, stride: int, anchor_scale: float, refine: bool):
    """One level -> flat per-cell (B, h*w, 5) grasps, (B, h*w) classes and scores."""
    conf = _field(out, "confidence").astype(jnp.float32)
    b = conf.shape[0]
    box = decode_box(_field(out, "box").astype(jnp.float32), stride, anchor_scale * stride)
    logits = _field(out, "angle")
    theta = refine_angle_soft_argmax(logits) if refine else best_bin_angle(logits)
    score = _cell_scores(out)
    category = _field(out, "category")
    if category.shape[-1] > 1:
        classes = jnp.argmax(category, axis=-1)
    else:
        classes = jnp.zeros(conf.shape, jnp.int32)
    grasps = jnp.concatenate([box, theta[..., None]], axis=-1)
    return grasps.reshape(b, -1, 5), classes.reshape(b, -1).astype(jnp.int32), score.reshape(b, -1)


@functools.partial(jax.jit, static_argnames=("anchor_scale", "top_k", "refine"))
def candidate_grasps(outputs, anchor_scale: float, top_k: int = 100,
                     refine: bool = True) -> dict[str, jax.Array]:
    """Head outputs -> the top-K cells over all levels per image (fixed shapes).

    Args:
      outputs: ``{"s8", "s16", "s32"}`` of GraspHeadOutput (or mappings with its fields).
      anchor_scale: ``DetectorConfig.anchor_scale``.
      top_k: K (clipped to the number of cells).
      refine: soft-argmax angle refinement (else the best bin's centre).

    Returns ``{"grasps": (B, K, 5) float32, "classes": (B, K) int32, "scores": (B, K) float32}``
    sorted by score, descending; pixels of the model input.
    """
    missing = [name for name in LEVELS if name not in outputs]
    if missing:
        raise ValueError(f"head outputs lack levels {missing}; got {sorted(outputs)}")
    parts = [_level_cells(outputs[level_name(stride)], stride, anchor_scale, refine)
             for stride in STRIDES]
    grasps = jnp.concatenate([p[0] for p in parts], axis=1)
    classes = jnp.concatenate([p[1] for p in parts], axis=1)
    scores = jnp.concatenate([p[2] for p in parts], axis=1)
    k = min(int(top_k), scores.shape[1])
    top_scores, idx = jax.lax.top_k(scores, k)
    return {"grasps": jnp.take_along_axis(grasps, idx[..., None], axis=1),
            "classes": jnp.take_along_axis(classes, idx, axis=1),
            "scores": top_scores}


def _cell_scores(out) -> jax.Array:
    """(B, h, w) graspable score of one level: sigmoid(confidence) x best class probability."""
    score = jax.nn.sigmoid(_field(out, "confidence").astype(jnp.float32))
    category = _field(out, "category")
    if category.shape[-1] > 1:
        score = score * jnp.max(jax.nn.softmax(category.astype(jnp.float32), axis=-1), axis=-1)
    return score


def score_heatmap(outputs) -> jax.Array:
    """(B, H/8, W/8) graspable-score map: per stride-8 cell, the maximum over the three levels
    of the score of the cell covering it (coarser levels repeated 2x / 4x). Values in [0, 1]."""
    maps = []
    for stride in STRIDES:
        m = _cell_scores(outputs[level_name(stride)])
        rep = stride // STRIDES[0]
        maps.append(jnp.repeat(jnp.repeat(m, rep, axis=1), rep, axis=2))
    return jnp.max(jnp.stack(maps, axis=0), axis=0)


def device_outputs(outputs, anchor_scale: float, top_k: int = 100,
                   refine: bool = True) -> dict[str, jax.Array]:
    """What the exported inference function returns: :func:`candidate_grasps` plus
    ``heatmap`` (:func:`score_heatmap`). Pure jnp, fixed shapes."""
    cands = candidate_grasps(outputs, anchor_scale, top_k, refine)
    return {**cands, "heatmap": score_heatmap(outputs)}
