"""Grasp evaluation metrics: the rectangle metric (Cornell / Jacquard) and VMRD's grasp-level mAPg.

All angles in grasp arrays are radians (``geometry`` conventions); thresholds are given in
degrees (angle) and as a plain fraction (Jaccard index). IoU is exact polygon IoU
(``geometry.iou_matrix``).

Rectangle metric: a predicted grasp is correct when, for one and the same ground-truth rectangle,
the angle difference folded modulo 180 deg is ``< angle_deg`` and the Jaccard index is
``> jaccard``. Both comparisons are strict; a value within ``TOLERANCE`` of its threshold counts
as *on* the threshold (so it fails) whatever the float rounding.

Predictions are arrays ``(K, 5)`` ``[x, y, w, h, theta]`` or ``(K, 7)`` with ``class, score``
appended (as returned by ``decode.decode_grasps``), ranked best first.
"""

from __future__ import annotations

import numpy as np

from graspformer_jax.geometry import (
    RECTANGLE_ANGLE_DEG,
    RECTANGLE_JACCARD,
    angle_difference,
    iou_matrix,
)

ANGLE_THRESHOLDS_DEG = (10, 15, 20, 25, 30)
JACCARD_THRESHOLDS = (0.20, 0.25, 0.30, 0.35)
TOLERANCE = 1e-9


def _as_grasp_rows(a, where: str, min_cols: int = 5) -> np.ndarray:
    """(K, >=min_cols) float64 array; an empty input becomes (0, min_cols)."""
    a = np.asarray(a, dtype=np.float64)
    if a.size == 0:
        return np.zeros((0, max(min_cols, a.shape[-1] if a.ndim == 2 else min_cols)))
    if a.ndim == 1:
        a = a[None]
    if a.ndim != 2 or a.shape[1] < min_cols:
        raise ValueError(f"{where}: expected a (K, {min_cols}+) array, got shape {a.shape}")
    return a


def _match_tables(pred, gts) -> tuple[np.ndarray, np.ndarray]:
    """IoU (K, N) and folded angle difference in degrees (K, N) between predictions and GTs."""
    pred = np.asarray(pred, np.float64).reshape(-1, np.shape(pred)[-1])[:, :5]
    gts = np.asarray(gts, np.float64).reshape(-1, 5)
    ious = iou_matrix(pred, gts)
    angles = np.degrees(angle_difference(pred[:, 4:5], gts[None, :, 4]))
    return ious, angles.reshape(ious.shape)


def _passes(ious, angles, angle_deg: float, jaccard: float) -> np.ndarray:
    """Elementwise rectangle test on tables from ``_match_tables`` -> bool, same shape."""
    return (angles < angle_deg - TOLERANCE) & (ious > jaccard + TOLERANCE)


def rectangle_correct(pred, gts, angle_deg: float = RECTANGLE_ANGLE_DEG,
                      jaccard: float = RECTANGLE_JACCARD) -> bool:
    """Whether one predicted grasp (5,) or (7,) passes the rectangle metric against any single
    ground-truth grasp of ``gts`` (N, 5). ``N == 0`` gives False."""
    pred = np.asarray(pred, np.float64).reshape(-1)
    if pred.shape[0] < 5:
        raise ValueError(f"prediction: expected 5 or 7 values, got {pred.shape[0]}")
    gts = np.asarray(gts, np.float64).reshape(-1, 5)
    if len(gts) == 0:
        return False
    ious, angles = _match_tables(pred[None, :5], gts)
    return bool(_passes(ious, angles, angle_deg, jaccard).any())


def _check_lengths(preds, gts):
    if len(preds) != len(gts):
        raise ValueError(f"{len(preds)} prediction arrays for {len(gts)} ground-truth arrays")


def _normalise(preds, gts):
    """Lists of (K_i, >=5) prediction and (N_i, 5) ground-truth float64 arrays."""
    _check_lengths(preds, gts)
    preds = [_as_grasp_rows(p, f"predictions of image {i}") for i, p in enumerate(preds)]
    gts = [_as_grasp_rows(g, f"ground truth of image {i}")[:, :5] for i, g in enumerate(gts)]
    return preds, gts


def _image_tables(preds, gts, k: int):
    """Per image: (ious (k', N), angles (k', N)) for its top-k predictions, k' <= k."""
    tables = []
    for p, g in zip(preds, gts, strict=True):
        p = p[:k]
        empty = np.zeros((len(p), len(g)))
        tables.append(_match_tables(p, g) if len(p) and len(g) else (empty, empty))
    return tables


def _failure_record(i, ids, n_pred, n_gt, ious, angles, angle_deg, jaccard) -> dict:
    """Why image ``i``'s top-1 prediction failed, with the nearest GT's IoU and angle."""
    rec = {"index": i, "n_predictions": n_pred, "n_ground_truth": n_gt}
    if ids is not None:
        rec["id"] = str(ids[i])
    if n_pred == 0:
        rec["reason"] = "no prediction"
    elif n_gt == 0:
        rec["reason"] = "no ground truth"
    else:
        j = int(np.argmax(ious[0]))  # the most overlapping GT rectangle
        rec["best_iou"] = float(ious[0, j])
        rec["angle_diff_deg_at_best_iou"] = float(angles[0, j])
        iou_ok = ious[0] > jaccard + TOLERANCE
        angle_ok = angles[0] < angle_deg - TOLERANCE
        if not iou_ok.any():
            rec["reason"] = "jaccard"
        elif not angle_ok.any():
            rec["reason"] = "angle"
        else:
            rec["reason"] = "angle and jaccard on different rectangles"
    return rec


def rectangle_accuracy(preds, gts, k: int = 1, angle_deg: float = RECTANGLE_ANGLE_DEG,
                       jaccard: float = RECTANGLE_JACCARD,
                       ids=None) -> dict:
    """Rectangle-metric accuracy over images.

    Args:
      preds: list of (K_i, 5|7) arrays ranked best first (K_i may be 0).
      gts: list of (N_i, 5) ground-truth grasps.
      k: also report top-k accuracy (correct when any of the first k predictions passes).
      ids: optional per-image names copied into the failure records.

    Returns a dict: ``accuracy`` (top-1, fraction), ``top_k_accuracy``, ``k``, ``n_images``,
    ``correct`` (per-image top-1 flags), ``correct_top_k``, ``failures`` (one record per image
    whose top-1 failed: index, id, reason, nearest-GT IoU and angle). An image without a
    prediction or without ground truth is a failure.
    """
    preds, gts = _normalise(preds, gts)
    tables = _image_tables(preds, gts, max(k, 1))
    correct, correct_k, failures = [], [], []
    for i, (ious, angles) in enumerate(tables):
        ok = _passes(ious, angles, angle_deg, jaccard).any(axis=1)  # per ranked prediction
        top1 = bool(ok[:1].any())
        correct.append(top1)
        correct_k.append(bool(ok[:k].any()))
        if not top1:
            failures.append(_failure_record(i, ids, len(preds[i]), len(gts[i]), ious, angles,
                                            angle_deg, jaccard))
    n = len(tables)
    return {
        "accuracy": float(np.mean(correct)) if n else 0.0,
        "top_k_accuracy": float(np.mean(correct_k)) if n else 0.0,
        "k": int(k),
        "n_images": n,
        "angle_deg": float(angle_deg),
        "jaccard": float(jaccard),
        "correct": correct,
        "correct_top_k": correct_k,
        "failures": failures,
    }


def accuracy_grid(preds, gts, angles_deg=ANGLE_THRESHOLDS_DEG, jaccards=JACCARD_THRESHOLDS,
                  k: int = 1) -> dict:
    """Top-k rectangle accuracy for every (angle threshold, Jaccard threshold) pair.

    Returns ``{"angles_deg": [...], "jaccards": [...], "k": k, "accuracy": [[...]]}`` with
    ``accuracy[a][j]`` for ``angles_deg[a]`` and ``jaccards[j]``.
    """
    tables = _image_tables(*_normalise(preds, gts), k)
    grid = np.zeros((len(angles_deg), len(jaccards)))
    for a, ang in enumerate(angles_deg):
        for j, jac in enumerate(jaccards):
            hits = [bool(_passes(iou, adiff, ang, jac).any()) for iou, adiff in tables]
            grid[a, j] = np.mean(hits) if hits else 0.0
    return {"angles_deg": [float(a) for a in angles_deg], "jaccards": [float(j) for j in jaccards],
            "k": int(k), "accuracy": grid.tolist()}


def average_precision(recall, precision) -> float:
    """All-point interpolated AP: area under the precision envelope
    ``p_interp(r) = max_{r' >= r} p(r')`` of a PR curve given as points sorted by recall."""
    r = np.concatenate([[0.0], np.asarray(recall, np.float64), [1.0]])
    p = np.concatenate([[0.0], np.asarray(precision, np.float64), [0.0]])
    p = np.maximum.accumulate(p[::-1])[::-1]
    steps = np.nonzero(r[1:] != r[:-1])[0]
    return float(np.sum((r[steps + 1] - r[steps]) * p[steps + 1]))


def _category_pr(entries, gt_by_image, n_pos, angle_deg, jaccard):
    """TP/FP of one category's predictions (sorted by score) -> (recall, precision, n_tp).

    ``entries``: list of (score, image, grasp (5,)) sorted by score, descending.
    ``gt_by_image``: image -> (grasps (M, 5), instances (M,)) of this category.
    PR points are taken only at the last prediction of each tied-score group, so the curve does
    not depend on the order of predictions with equal scores.
    """
    matched: dict[int, set] = {}
    tp = np.zeros(len(entries))
    for e, (_, img, grasp) in enumerate(entries):
        if img not in gt_by_image:
            continue
        g, inst = gt_by_image[img]
        free = np.array([x not in matched.setdefault(img, set()) for x in inst])
        if not free.any():
            continue
        ious, angles = _match_tables(grasp[None], g)
        ok = _passes(ious[0], angles[0], angle_deg, jaccard) & free
        if ok.any():  # match the object of the most overlapping passing grasp
            best = int(np.argmax(np.where(ok, ious[0], -1.0)))
            matched[img].add(inst[best])
            tp[e] = 1.0
    ctp = np.cumsum(tp)
    cfp = np.cumsum(1.0 - tp)
    scores = np.array([s for s, _, _ in entries])
    last_of_tie = np.append(scores[1:] != scores[:-1], True) if len(scores) else np.zeros(0, bool)
    recall = ctp[last_of_tie] / max(n_pos, 1)
    precision = ctp[last_of_tie] / np.maximum(ctp[last_of_tie] + cfp[last_of_tie], 1e-12)
    return recall, precision, int(ctp[-1]) if len(ctp) else 0


def mapg(preds, gt_grasps, gt_classes, gt_instances, angle_deg: float = RECTANGLE_ANGLE_DEG,
         jaccard: float = RECTANGLE_JACCARD) -> dict:
    """Grasp-level mean average precision with categories (VMRD), see docs/evaluation.md.

    Per category c, all predicted grasps of class c over all images are ranked by score. A
    prediction is a true positive when it passes the rectangle metric against a ground-truth
    grasp, of category c and in the same image, of an object not matched yet (the object of the
    most overlapping such grasp becomes matched); otherwise it is a false positive. Positives =
    number of ground-truth objects of category c (objects = distinct instance ids per image that
    carry at least one grasp). AP is all-point interpolated; mAPg is the mean over the
    categories present in the ground truth (a category without predictions has AP 0).

    Args:
      preds: list of (K_i, 7) arrays ``[x, y, w, h, theta, class, score]``.
      gt_grasps: list of (N_i, 5); gt_classes, gt_instances: lists of (N_i,) ints.

    Returns ``{"mapg", "categories" (GT categories, sorted), "per_category": {c: {"ap",
    "n_positives", "n_predictions", "n_true_positives"}}, "predicted_only": [categories with
    predictions but no ground truth]}``.
    """
    _check_lengths(preds, gt_grasps)
    _check_lengths(gt_classes, gt_grasps)
    _check_lengths(gt_instances, gt_grasps)
    gt: dict[int, dict[int, tuple]] = {}  # category -> image -> (grasps, instances)
    for i, (g, c, inst) in enumerate(zip(gt_grasps, gt_classes, gt_instances, strict=True)):
        g = np.asarray(g, np.float64).reshape(-1, 5)
        c = np.asarray(c).reshape(-1).astype(np.int64)
        inst = np.asarray(inst).reshape(-1).astype(np.int64)
        if not len(g) == len(c) == len(inst):
            raise ValueError(f"image {i}: {len(g)} grasps, {len(c)} classes, {len(inst)} instances")
        for cat in np.unique(c):
            sel = c == cat
            gt.setdefault(int(cat), {})[i] = (g[sel], inst[sel])
    by_cat: dict[int, list] = {}
    for i, p in enumerate(preds):
        p = _as_grasp_rows(p, f"predictions of image {i}", min_cols=7) if np.size(p) else []
        for row in p:
            by_cat.setdefault(int(row[5]), []).append((float(row[6]), i, row[:5]))
    per_category = {}
    for cat in sorted(gt):
        n_pos = sum(len(np.unique(inst)) for _, inst in gt[cat].values())
        entries = sorted(by_cat.get(cat, []), key=lambda e: -e[0])  # stable: ties keep order
        rec, prec, n_tp = _category_pr(entries, gt[cat], n_pos, angle_deg, jaccard)
        per_category[cat] = {"ap": average_precision(rec, prec) if len(rec) else 0.0,
                             "n_positives": int(n_pos), "n_predictions": len(entries),
                             "n_true_positives": n_tp}
    aps = [v["ap"] for v in per_category.values()]
    return {"mapg": float(np.mean(aps)) if aps else 0.0, "categories": sorted(gt),
            "per_category": per_category,
            "predicted_only": sorted(set(by_cat) - set(gt)),
            "angle_deg": float(angle_deg), "jaccard": float(jaccard)}
