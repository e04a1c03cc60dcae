"""From the detector's candidate grasps to ranked grasps per image: the host part of decoding
(NumPy, no JAX), with its settings (:class:`DecodeSettings`).

* ``candidates.candidate_grasps`` (jnp, the device part, inside the exported function and the
  ONNX graph) gives the top-K cells of each image: ``grasps`` (B, K, 5), ``classes``, ``scores``.
* :func:`select_grasps` (here): score threshold, wrap the angle, greedy rotated-rectangle NMS
  with exact polygon IoU (``geometry.paired_iou``, on the pairs whose bound allows an overlap
  above the threshold), optional box voting, rank decay and caps, giving (K', 7) rows
  ``[x, y, w, h, theta, class, score]`` ranked by score, in input-image pixels.

:func:`decode_grasps` runs both on head outputs. ``to_original`` (from ``transforms``) maps rows
back to the source image's pixels; :func:`grasp_records` turns rows into JSON-able dicts.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import numpy as np

from graspformer_jax import geometry
from graspformer_jax.data.transforms import to_original  # noqa: F401  (re-exported, see docstring)
from graspformer_jax.evaluation.validation import MAPG_KEEP_PER_IMAGE
from graspformer_jax.geometry import weighted_mean_grasp, wrap_angle


@dataclasses.dataclass(frozen=True)
class DecodeSettings:
    """Host-side decoding: keep scores >= ``score_threshold``, rotated NMS at ``nms_iou``
    (per class when ``class_aware``), each class's r-th grasp scored ``score * rank_decay**r``
    (None: off; :func:`decay_by_class_rank`), at most ``max_per_class`` of one class (None:
    no cap) and ``max_grasps`` per image (None: all); with ``vote_iou`` each kept grasp's box
    is the score-weighted mean of the candidates overlapping it by IoU > ``vote_iou``
    (:func:`vote_boxes`; None: off). ``max_grasps`` defaults to the count the mAPg
    protocol scores (``MAPG_KEEP_PER_IMAGE``): one default for every entry point (a bundle
    stores its own, which ``load``, ``predict``, ``eval`` and ``serve`` honour)."""

    score_threshold: float = 0.0
    nms_iou: float = 0.5
    max_grasps: int | None = MAPG_KEEP_PER_IMAGE
    class_aware: bool = True
    max_per_class: int | None = None
    rank_decay: float | None = None
    vote_iou: float | None = None

    def select_kwargs(self) -> dict:
        """The keywords of :func:`select_grasps` / :func:`select_candidates`."""
        return dataclasses.asdict(self)


def rotated_nms(grasps, scores, iou_threshold: float, classes=None,
                max_keep: int | None = None) -> np.ndarray:
    """Greedy NMS on rotated rectangles with exact polygon IoU.

    Args:
      grasps: (K, 5); scores: (K,); classes: optional (K,): only same-class grasps suppress
      each other. A grasp is dropped when its IoU with a kept, higher-scored one is
      ``> iou_threshold``; ``iou_threshold >= 1`` disables NMS. ``max_keep``: stop after
      this many kept (None: all).

    The IoU is computed, all at once, only for the pairs that may overlap by more than the
    threshold (``geometry.pairs_may_exceed``: on the shipped models' candidates a few in a
    hundred); the greedy pass then walks the ranking, each kept grasp dropping those left
    below it that it overlaps. Returns the kept indices, by descending score (ties keep
    input order).
    """
    grasps = np.asarray(grasps, np.float64).reshape(-1, 5)
    order = np.argsort(-np.asarray(scores, np.float64), kind="stable")
    if len(order) == 0 or iou_threshold >= 1:
        return order[:max_keep]
    ranked = grasps[order]
    first, later = geometry.pairs_may_exceed(
        ranked, iou_threshold, None if classes is None else np.asarray(classes)[order])
    over = geometry.paired_iou(ranked[first], ranked[later]) > iou_threshold
    return order[greedy_keep(len(order), first[over], later[over], max_keep)]


def greedy_keep(n: int, first, later, max_keep: int | None = None) -> np.ndarray:
    """Greedy suppression over ranks ``0 .. n - 1`` (best first): rank ``later[i]`` is
    dropped when rank ``first[i]`` (< it) is kept. Returns the kept ranks, ascending, at most
    ``max_keep`` (None: no cap)."""
    dropped_by: dict[int, list[int]] = {}
    for f, l in zip(np.asarray(first).tolist(), np.asarray(later).tolist(), strict=True):
        dropped_by.setdefault(f, []).append(l)
    dropped: set[int] = set()
    keep: list[int] = []
    for i in range(n):
        if i in dropped:
            continue
        keep.append(i)
        if max_keep is not None and len(keep) >= max_keep:
            break
        dropped.update(dropped_by.get(i, ()))
    return np.asarray(keep, np.int64)


def cap_per_class(classes, order, max_per_class: int) -> np.ndarray:
    """The ranked indices ``order`` without those past the ``max_per_class``-th of their
    class (rank order kept)."""
    seen: dict[int, int] = {}
    keep = []
    for i in order:
        c = int(classes[i])
        seen[c] = seen.get(c, 0) + 1
        if seen[c] <= max_per_class:
            keep.append(i)
    return np.asarray(keep, np.int64)


def decay_by_class_rank(classes, scores, order, rank_decay: float):
    """Soft per-category cap: the grasp of rank ``r`` within its class in ``order`` (0 = the
    class's best) gets score ``score * rank_decay**r``. Returns ``(order, decayed)``: the
    indices of ``order`` re-ranked by the decayed score (descending, stable) and the (K,)
    decayed scores, indexed like ``scores``."""
    decayed = np.asarray(scores, np.float64).copy()
    seen: dict[int, int] = {}
    for i in order:
        c = int(classes[i])
        decayed[i] *= rank_decay ** seen.get(c, 0)
        seen[c] = seen.get(c, 0) + 1
    new = np.asarray(order, np.int64)
    return new[np.argsort(-decayed[new], kind="stable")], decayed


def rerank_rows(rows, *, rank_decay: float | None = None, max_per_class: int | None = None,
                max_grasps: int | None = None) -> np.ndarray:
    """The steps after NMS, on (K, 7) rows ranked by score: the rank decay
    (:func:`decay_by_class_rank`; the rows carry the decayed score), at most ``max_per_class``
    of each class, then at most ``max_grasps`` (None: each step off)."""
    rows = np.asarray(rows, np.float64).reshape(-1, 7)
    order, scores = np.arange(len(rows)), rows[:, 6]
    if rank_decay is not None:
        order, scores = decay_by_class_rank(rows[:, 5], scores, order, float(rank_decay))
    if max_per_class is not None:
        order = cap_per_class(rows[:, 5], order, max_per_class)
    if max_grasps is not None:
        order = order[:max_grasps]
    out = rows[order]
    out[:, 6] = scores[order]
    return out


def check_vote_iou(vote_iou) -> float:
    """``vote_iou`` as a float; ValueError unless it is a number in [0, 1)."""
    try:
        value = float(vote_iou)
    except (TypeError, ValueError):
        value = float("nan")
    if not 0.0 <= value < 1.0:
        raise ValueError(f"vote_iou must be in [0, 1), got {vote_iou!r}")
    return value


def vote_boxes(kept, kept_classes, grasps, scores, classes, vote_iou: float,
               class_aware: bool = True) -> np.ndarray:
    """Box voting (Gidaris & Komodakis 2015): each of the (M, 5) ``kept`` grasps becomes the
    score-weighted :func:`geometry.weighted_mean_grasp` of the (K, 5) candidates ``grasps``
    whose IoU with it is ``> vote_iou`` (of its class when ``class_aware``), itself included
    when it is a candidate. A kept grasp no candidate overlaps stays as it is. Returns (M, 5)."""
    kept = np.asarray(kept, np.float64).reshape(-1, 5)
    vote_iou = check_vote_iou(vote_iou)
    grasps = np.asarray(grasps, np.float64).reshape(-1, 5)
    if len(kept) == 0 or len(grasps) == 0:
        return kept
    members = geometry.iou_matrix(kept, grasps) > vote_iou
    if class_aware:
        members &= np.asarray(kept_classes)[:, None] == np.asarray(classes)[None, :]
    weights = np.asarray(scores, np.float64)
    out = kept.copy()
    for i in range(len(kept)):
        m = members[i] & (weights > 0)
        if np.any(m):
            out[i] = weighted_mean_grasp(grasps[m], weights[m])
    return out


def select_grasps(grasps, classes, scores, *, score_threshold: float = 0.0,
                  nms_iou: float = 0.5, max_grasps: int | None = None,
                  image_size=None, class_aware: bool = True,
                  max_per_class: int | None = None,
                  rank_decay: float | None = None,
                  vote_iou: float | None = None) -> np.ndarray:
    """Host part for one image: (K, 5), (K,), (K,) candidates -> (K', 7) ranked rows.

    Drops scores ``< score_threshold`` and, with ``image_size = (H, W)``, centres outside
    ``[-0.5, W - 0.5) x [-0.5, H - 0.5)`` (e.g. padding); wraps theta; runs NMS (per class
    when ``class_aware``); with ``vote_iou`` each kept grasp's geometry becomes the
    :func:`vote_boxes` mean of the candidates overlapping it (None: off); then
    :func:`rerank_rows`: with ``rank_decay`` each class's r-th grasp is scored
    ``score * rank_decay**r`` and re-ranked, at most ``max_per_class`` of each class are kept
    (None: no cap), then at most ``max_grasps`` in all. Without rank decay and per-class cap
    the first ``max_grasps`` that NMS keeps are the answer, so NMS stops there.
    """
    g = np.asarray(grasps, np.float64).reshape(-1, 5).copy()
    c = np.asarray(classes).reshape(-1).astype(np.float64)
    s = np.asarray(scores, np.float64).reshape(-1)
    keep = s >= score_threshold
    if image_size is not None:
        h, w = image_size
        keep &= (g[:, 0] >= -0.5) & (g[:, 0] < w - 0.5) & (g[:, 1] >= -0.5) & (g[:, 1] < h - 0.5)
    g, c, s = g[keep], c[keep], s[keep]
    g[:, 4] = wrap_angle(g[:, 4])
    reranked = rank_decay is not None or max_per_class is not None
    order = rotated_nms(g, s, nms_iou, c if class_aware else None,
                        max_keep=None if reranked else max_grasps)
    kept = g[order]
    if vote_iou is not None:
        kept = vote_boxes(kept, c[order], g, s, c, vote_iou, class_aware)
    rows = np.concatenate([kept, c[order, None], s[order, None]], axis=1)
    return rerank_rows(rows, rank_decay=rank_decay, max_per_class=max_per_class,
                       max_grasps=max_grasps)


def decode_grasps(outputs, model_cfg, *, score_threshold: float = 0.0, top_k: int = 100,
                  nms_iou: float = 0.5, max_grasps: int | None = None, image_size=None,
                  refine_angle: bool = True, class_aware: bool = True,
                  max_per_class: int | None = None,
                  rank_decay: float | None = None,
                  vote_iou: float | None = None) -> list[np.ndarray]:
    """Head outputs of a batch -> per image a (K', 7) float64 array
    ``[x, y, w, h, theta (rad), class, score]`` ranked by score, in input-image pixels.

    ``top_k`` candidates per image are taken on device before the threshold and NMS
    (``candidates.candidate_grasps``); ``model_cfg`` is the DetectorConfig (its
    ``anchor_scale`` is used).
    """
    # here, not at the top: the device part imports jax, which the host part (the onnx
    # runtime's process) never needs
    from graspformer_jax.evaluation.candidates import candidate_grasps

    cands = candidate_grasps(outputs, float(model_cfg.anchor_scale), int(top_k),
                             bool(refine_angle))  # select_candidates copies them to the host
    return select_candidates(cands, score_threshold=score_threshold, nms_iou=nms_iou,
                             max_grasps=max_grasps, image_size=image_size,
                             class_aware=class_aware, max_per_class=max_per_class,
                             rank_decay=rank_decay, vote_iou=vote_iou)


def select_candidates(cands: Mapping, **kwargs) -> list[np.ndarray]:
    """:func:`select_grasps` over a batch of ``candidates.candidate_grasps`` outputs (NumPy or
    jnp)."""
    g, c, s = (np.asarray(cands[k]) for k in ("grasps", "classes", "scores"))
    return [select_grasps(g[i], c[i], s[i], **kwargs) for i in range(g.shape[0])]


def grasp_records(rows, class_names=None) -> list[dict]:
    """(K, 7) rows -> JSON-able dicts ``x, y, w, h`` (pixels), ``theta_deg``, ``class``,
    ``score`` (and ``class_name`` when ``class_names`` is given)."""
    out = []
    for r in np.asarray(rows, np.float64).reshape(-1, 7):
        rec = {"x": round(float(r[0]), 2), "y": round(float(r[1]), 2),
               "w": round(float(r[2]), 2), "h": round(float(r[3]), 2),
               "theta_deg": round(float(np.degrees(r[4])), 2), "class": int(r[5]),
               "score": round(float(r[6]), 4)}
        if class_names is not None:
            rec["class_name"] = str(class_names[int(r[5])])
        out.append(rec)
    return out
