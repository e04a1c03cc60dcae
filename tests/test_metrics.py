"""Metric tests on hand-made cases whose answers are computed by hand (closed forms below)."""

import math

import numpy as np
import pytest

from graspformer_jax.evaluation import metrics as m

RAD = math.pi / 180


def g(x, y, w, h, theta_deg, cls=None, score=None):
    row = [x, y, w, h, theta_deg * RAD]
    if cls is not None:
        row += [cls, score]
    return np.array(row, float)


def shifted_iou(w, dx):
    """IoU of two equal axis-aligned w x h rectangles shifted by dx along w: (w-dx)/(w+dx)."""
    return (w - dx) / (w + dx)


def rotated_square_iou(phi_deg):
    """IoU of two concentric equal squares rotated by phi: overlap = 2a^2 / (1 + cos + sin)."""
    p = phi_deg * RAD
    overlap = 2 / (1 + math.cos(p) + math.sin(p))
    return overlap / (2 - overlap)


def test_closed_forms_agree_with_geometry_iou():
    # Sanity of the closed forms themselves (45 deg: the regular octagon, IoU = 1/sqrt 2).
    assert rotated_square_iou(45) == pytest.approx(1 / math.sqrt(2))
    from graspformer_jax.geometry import iou
    assert iou(g(0, 0, 10, 10, 0), g(0, 0, 10, 10, 12)) == pytest.approx(rotated_square_iou(12))
    assert iou(g(50, 50, 20, 10, 0), g(61, 50, 20, 10, 0)) == pytest.approx(shifted_iou(20, 11))


@pytest.mark.parametrize("dx, expected", [(11, True), (12, False), (13, False)])
def test_jaccard_threshold_is_strict(dx, expected):
    # (20-dx)/(20+dx): dx=11 -> 0.290, dx=12 -> exactly 0.25 (not > 0.25), dx=13 -> 0.212.
    gt = g(50, 50, 20, 10, 0)[None]
    assert m.rectangle_correct(g(50 + dx, 50, 20, 10, 0), gt) is expected


@pytest.mark.parametrize("dtheta, expected", [(29.9, True), (30.0, False), (-30.0, False)])
def test_angle_threshold_is_strict(dtheta, expected):
    # Rotated squares keep a high IoU (0.577 at 30 deg), so only the angle decides.
    assert rotated_square_iou(30) > 0.25
    gt = g(0, 0, 10, 10, 0)[None]
    assert m.rectangle_correct(g(0, 0, 10, 10, dtheta), gt) is expected


def test_plus_minus_90_wrap():
    # +89 and -89 deg differ by 2 deg modulo 180; nearly the same rectangle.
    assert m.rectangle_correct(g(30, 30, 40, 10, -89), g(30, 30, 40, 10, 89)[None])
    assert m.rectangle_correct(g(30, 30, 40, 10, -90), g(30, 30, 40, 10, 85)[None])
    # Without the fold the raw difference (178 deg) would fail; and a real 90 deg turn fails.
    assert not m.rectangle_correct(g(30, 30, 40, 10, 0), g(30, 30, 40, 10, 89)[None])


def test_same_ground_truth_rectangle_must_satisfy_both():
    # GT A: overlaps (IoU 1/sqrt2) but 45 deg off; GT B: right angle but far away.
    pred = g(0, 0, 10, 10, 45)
    gt_a = g(0, 0, 10, 10, 0)
    gt_b = g(200, 200, 10, 10, 45)
    assert not m.rectangle_correct(pred, np.stack([gt_a, gt_b]))
    assert m.rectangle_correct(pred, np.stack([gt_a, gt_b]), angle_deg=50)
    acc = m.rectangle_accuracy([pred[None]], [np.stack([gt_a, gt_b])])
    assert acc["accuracy"] == 0.0
    assert acc["failures"][0]["reason"] == "angle and jaccard on different rectangles"
    assert acc["failures"][0]["best_iou"] == pytest.approx(1 / math.sqrt(2))
    assert acc["failures"][0]["angle_diff_deg_at_best_iou"] == pytest.approx(45)


def test_seven_column_predictions_and_empty_ground_truth():
    assert m.rectangle_correct(g(0, 0, 10, 10, 0, cls=3, score=0.9), g(0, 0, 10, 10, 5)[None])
    assert not m.rectangle_correct(g(0, 0, 10, 10, 0), np.zeros((0, 5)))


def test_accuracy_top_k_and_images_without_predictions():
    gt = g(50, 50, 20, 10, 0)[None]
    good = g(51, 50, 20, 10, 3)
    bad = g(50, 50, 20, 10, 80)
    preds = [np.stack([good, bad]),       # top-1 right
             np.stack([bad, bad, good]),  # right only at rank 3
             np.zeros((0, 7)),            # no prediction: a failure
             np.stack([bad])]             # wrong
    res = m.rectangle_accuracy(preds, [gt] * 4, k=3, ids=["a", "b", "c", "d"])
    assert res["correct"] == [True, False, False, False]
    assert res["correct_top_k"] == [True, True, False, False]
    assert res["accuracy"] == pytest.approx(0.25)
    assert res["top_k_accuracy"] == pytest.approx(0.5)
    fails = {f["id"]: f for f in res["failures"]}
    assert set(fails) == {"b", "c", "d"}
    assert fails["c"]["reason"] == "no prediction"
    assert fails["d"]["reason"] == "angle"
    assert m.rectangle_accuracy(preds, [gt] * 4, k=2)["top_k_accuracy"] == pytest.approx(0.25)


def test_accuracy_rejects_mismatched_inputs():
    with pytest.raises(ValueError, match="2 prediction arrays for 1"):
        m.rectangle_accuracy([np.zeros((0, 5))] * 2, [np.zeros((1, 5))])
    with pytest.raises(ValueError, match="image 0"):
        m.rectangle_accuracy([np.zeros((3, 4))], [np.zeros((1, 5))])


def test_accuracy_grid_by_hand():
    gt_square = g(0, 0, 10, 10, 0)[None]
    gt_bar = g(50, 50, 20, 10, 0)[None]
    preds = [g(0, 0, 10, 10, 12)[None],     # IoU 0.843, angle 12: fails only at 10 deg
             g(57, 50, 20, 10, 0)[None],    # IoU 13/27 = 0.481, angle 0: always right
             g(60, 50, 20, 10, 0)[None]]    # IoU 1/3: fails at Jaccard 0.35
    assert rotated_square_iou(12) > 0.35
    res = m.accuracy_grid(preds, [gt_square, gt_bar, gt_bar])
    angles, jacs = res["angles_deg"], res["jaccards"]
    assert angles == [10, 15, 20, 25, 30] and jacs == pytest.approx([0.2, 0.25, 0.3, 0.35])
    expected = [[((a > 12) + 1 + (j < 1 / 3)) / 3 for j in jacs] for a in angles]
    np.testing.assert_allclose(res["accuracy"], expected)
    # The default cell equals rectangle_accuracy.
    assert res["accuracy"][4][1] == pytest.approx(
        m.rectangle_accuracy(preds, [gt_square, gt_bar, gt_bar])["accuracy"])


def test_average_precision_by_hand():
    # Envelope: 1 up to recall 0.5, then 2/3 up to recall 1.0 -> 0.5 + 0.5 * 2/3.
    assert m.average_precision([0.5, 0.5, 1.0], [1.0, 0.5, 2 / 3]) == pytest.approx(5 / 6)
    assert m.average_precision([0.25, 0.5], [1.0, 1.0]) == pytest.approx(0.5)


def vmrd_case():
    """Image 0: objects 1 (two grasps) and 2 of category 0. Image 1: object 3 (category 0) and
    object 4 (category 1)."""
    gts = [np.stack([g(50, 50, 20, 10, 0), g(50, 50, 20, 10, 60), g(150, 50, 20, 10, 0)]),
           np.stack([g(50, 150, 20, 10, 0), g(150, 150, 20, 10, 0)])]
    classes = [np.array([0, 0, 0]), np.array([0, 1])]
    instances = [np.array([1, 1, 2]), np.array([3, 4])]
    return gts, classes, instances


def test_mapg_by_hand():
    gts, classes, instances = vmrd_case()
    preds = [np.stack([g(50, 50, 20, 10, 2, cls=0, score=0.9),    # TP: object 1
                       g(50, 50, 20, 10, 58, cls=0, score=0.8),   # object 1's other grasp: FP
                       g(150, 50, 20, 10, 0, cls=2, score=0.95)]),  # category without GT
             np.stack([g(100, 100, 20, 10, 0, cls=0, score=0.7),  # nothing there: FP
                       g(50, 150, 20, 10, 0, cls=0, score=0.6),   # TP: object 3
                       g(150, 150, 20, 10, 0, cls=0, score=0.5)])]  # category 1 object, class 0
    res = m.mapg(preds, gts, classes, instances)
    # Category 0: positives 3; ranked TP FP FP TP FP -> PR points (1/3, 1), (1/3, 1/2),
    # (1/3, 1/3), (2/3, 1/2), (2/3, 2/5): AP = 1/3 * 1 + 1/3 * 1/2 = 1/2.
    c0 = res["per_category"][0]
    assert c0["n_positives"] == 3 and c0["n_predictions"] == 5 and c0["n_true_positives"] == 2
    assert c0["ap"] == pytest.approx(0.5)
    # Category 1 has ground truth but no prediction: AP 0. Category 2 is not averaged.
    assert res["per_category"][1] == {"ap": 0.0, "n_positives": 1, "n_predictions": 0,
                                      "n_true_positives": 0}
    assert res["categories"] == [0, 1] and res["predicted_only"] == [2]
    assert res["mapg"] == pytest.approx(0.25)


@pytest.mark.parametrize("order", [(0, 1), (1, 0)])
def test_mapg_tied_scores_do_not_depend_on_order(order):
    gts = [g(50, 50, 20, 10, 0)[None]]
    hit = g(50, 50, 20, 10, 0, cls=0, score=0.5)
    miss = g(150, 50, 20, 10, 0, cls=0, score=0.5)
    preds = [np.stack([[hit, miss][i] for i in order])]
    res = m.mapg(preds, gts, [np.array([0])], [np.array([7])])
    # One threshold, recall 1 at precision 1/2 -> AP 1/2 whichever comes first.
    assert res["mapg"] == pytest.approx(0.5)


def test_mapg_images_without_predictions_and_perfect_score():
    gts, classes, instances = vmrd_case()
    preds = [np.stack([g(50, 50, 20, 10, 60, cls=0, score=0.9),
                       g(150, 50, 20, 10, 0, cls=0, score=0.8)]),
             np.zeros((0, 7))]
    res = m.mapg(preds, gts, classes, instances)
    # Category 0: TP, TP, then object 3 never found: PR (1/3, 1), (2/3, 1) -> AP 2/3.
    assert res["per_category"][0]["ap"] == pytest.approx(2 / 3)
    assert res["mapg"] == pytest.approx(1 / 3)
    perfect = [np.stack([g(50, 50, 20, 10, 0, cls=0, score=0.9),
                         g(150, 50, 20, 10, 0, cls=0, score=0.8)]),
               np.stack([g(50, 150, 20, 10, 0, cls=0, score=0.7),
                         g(150, 150, 20, 10, 0, cls=1, score=0.6)])]
    assert m.mapg(perfect, gts, classes, instances)["mapg"] == pytest.approx(1.0)


def test_mapg_rejects_inconsistent_ground_truth():
    with pytest.raises(ValueError, match="image 0: 1 grasps, 2 classes"):
        m.mapg([np.zeros((0, 7))], [np.zeros((1, 5)) + 1], [np.array([0, 1])], [np.array([0])])
