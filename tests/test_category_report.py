"""Decoding for clutter and the per-category report, on a hand-made scene whose answers are
worked out by hand: per-category vs class-agnostic NMS, the per-category cap, the grasps kept
per image, per-category AP and its table, Markdown and bar chart."""

import math

import cv2
import numpy as np
import pytest

from graspformer_jax.evaluation import category_report as cr
from graspformer_jax.evaluation import decode, metrics

NAMES = ["box", "pen"]


def g(x, y, cls=None, score=None, w=20.0, h=10.0, theta_deg=0.0):
    row = [x, y, w, h, math.radians(theta_deg)]
    return np.array(row + ([] if cls is None else [cls, score]), float)


# One image, two objects: object 1 (category 0, "box") at (50, 50), object 2 (category 1,
# "pen") at (150, 50); one ground-truth grasp each.
GT = [np.stack([g(50, 50), g(150, 50)])]
GT_CLASSES = [np.array([0, 1])]
GT_INSTANCES = [np.array([1, 2])]

# Candidates before NMS (device top-K, by score):
#  c1 box on object 1 (0.90)            -> TP for "box"
#  c2 box, c1 moved 1 px (0.80)          IoU with c1 = 19/21 = 0.905: suppressed by c1
#  c3 box where nothing is (0.70)       -> FP
#  c5 box on object 2, wrong category (0.65)
#  c4 pen on object 2 (0.60)            -> TP for "pen"; IoU 1 with c5
CANDIDATES = np.stack([g(50, 50), g(51, 50), g(100, 50), g(150, 50), g(150, 50)])
CLASSES = np.array([0, 0, 0, 0, 1])
SCORES = np.array([0.90, 0.80, 0.70, 0.65, 0.60])


def select(**kwargs):
    return decode.select_grasps(CANDIDATES, CLASSES, SCORES, nms_iou=0.5, **kwargs)


def test_per_category_nms_by_hand():
    # per category: c2 goes (same class as c1, IoU 0.905); c4 stays beside c5 (other class)
    kept = select()
    assert kept[:, 6].tolist() == [0.90, 0.70, 0.65, 0.60]
    assert kept[:, 5].tolist() == [0, 0, 0, 1]
    # class-agnostic: c5 (box, 0.65) also suppresses the right pen c4 (IoU 1)
    assert select(class_aware=False)[:, 6].tolist() == [0.90, 0.70, 0.65]
    # at most one per category: c3 and c5 go (second and third box), the pen stays
    assert select(max_per_class=1)[:, 6].tolist() == [0.90, 0.60]
    assert select(max_per_class=1, max_grasps=1)[:, 6].tolist() == [0.90]
    assert select(class_aware=False, max_per_class=1)[:, 6].tolist() == [0.90]


def test_rank_decay_by_hand():
    # after per-category NMS: box .90, box .70, box .65 (class ranks 0, 1, 2), pen .60 (rank 0)
    kept = select(rank_decay=0.5)
    assert kept[:, 6].tolist() == pytest.approx([0.90, 0.60, 0.35, 0.1625])
    assert kept[:, 5].tolist() == [0, 1, 0, 0]
    assert kept[:, 0].tolist() == [50, 150, 100, 150]
    assert select(rank_decay=1.0)[:, 6].tolist() == select()[:, 6].tolist()  # 1: no change
    assert select(rank_decay=0.5, max_per_class=1)[:, 6].tolist() == pytest.approx([0.9, 0.6])
    order, decayed = decode.decay_by_class_rank(np.array([3, 3, 7, 3]),
                                                np.array([0.9, 0.8, 0.5, 0.4]),
                                                np.array([0, 1, 2, 3]), 0.1)
    assert decayed.tolist() == pytest.approx([0.9, 0.08, 0.5, 0.004])
    assert order.tolist() == [0, 2, 1, 3]


def test_rank_decay_keeps_a_second_chance_that_the_cap_drops():
    # image A: a box whose best-scored grasp misses (.9, 60 px off) and whose second hits (.8);
    # image B: a box hit by its only grasp (.7). Positives: 2 objects.
    gts = [np.stack([g(50, 50)]), np.stack([g(50, 50)])]
    cls, inst = [np.array([0]), np.array([0])], [np.array([1]), np.array([1])]
    cands = [(np.stack([g(110, 50), g(50, 50)]), np.array([0.9, 0.8])),
             (np.stack([g(50, 50)]), np.array([0.7]))]

    def rows(**kw):
        return [decode.select_grasps(c, np.zeros(len(s), int), s, **kw) for c, s in cands]

    # cap 1: [A .9 FP, B .7 TP] -> recall 1/2 at precision 1/2: AP 0.25
    assert metrics.mapg(rows(max_per_class=1), gts, cls, inst)["mapg"] == pytest.approx(0.25)
    # decay 0.5: [A .9 FP, B .7 TP, A .4 TP] -> precision envelope 2/3 over recall 0-1: AP 2/3
    assert metrics.mapg(rows(rank_decay=0.5), gts, cls, inst)["mapg"] == pytest.approx(2 / 3)


def test_per_category_ap_by_hand():
    res = metrics.mapg([select()], GT, GT_CLASSES, GT_INSTANCES)
    rows = cr.category_rows(res, NAMES)
    # box: TP (0.90), FP (0.70), FP (0.65, object 2 is a pen) -> recall 1 at precision 1: AP 1
    # pen: TP (0.60) -> AP 1
    assert rows == [
        {"id": 0, "name": "box", "ap": 1.0, "n_objects": 1, "n_predictions": 3,
         "n_true_positives": 1},
        {"id": 1, "name": "pen", "ap": 1.0, "n_objects": 1, "n_predictions": 1,
         "n_true_positives": 1}]
    # keep 3: the pen is cut off -> pen AP 0, mAPg 1/2
    res3 = metrics.mapg([select(max_grasps=3)], GT, GT_CLASSES, GT_INSTANCES)
    assert [r["ap"] for r in cr.category_rows(res3, NAMES)] == [1.0, 0.0]
    assert res3["mapg"] == pytest.approx(0.5)
    # a second box object missed: box recall 1/2 at precision 1 -> AP 1/2
    gt2 = [np.stack([g(50, 50), g(150, 50), g(50, 120)])]
    res2 = metrics.mapg([select()], gt2, [np.array([0, 1, 0])], [np.array([1, 2, 3])])
    assert res2["per_category"][0]["ap"] == pytest.approx(0.5)
    text = cr.format_category_table(cr.category_rows(res2, NAMES), res2["mapg"])
    assert "box" in text and " 50.0" in text and "mAPg" in text and " 75.0" in text


def test_sensitivity_to_grasps_kept_and_nms_by_hand():
    cands = [{"grasps": CANDIDATES, "classes": CLASSES, "scores": SCORES}]
    table = cr.decoding_sensitivity(cands, GT, GT_CLASSES, GT_INSTANCES, lambda i, r: r,
                                    score_threshold=0.0, nms_iou=0.5, keeps=(1, 2, 3, 4))
    got = {(r["nms"], r["max_per_class"], r["keep"]): r["mapg"] for r in table
           if r["rank_decay"] is None}
    expected = {
        # per category, no cap: [box .90, box .70, box .65, pen .60]
        ("per category", None, 1): 0.5, ("per category", None, 2): 0.5,
        ("per category", None, 3): 0.5, ("per category", None, 4): 1.0,
        # per category, <= 1 per category: [box .90, pen .60]
        ("per category", 1, 1): 0.5, ("per category", 1, 2): 1.0,
        ("per category", 1, 3): 1.0, ("per category", 1, 4): 1.0,
        # per category, <= 2 per category: [box .90, box .70, pen .60]
        ("per category", 2, 2): 0.5, ("per category", 2, 3): 1.0,
        # class-agnostic: the pen is suppressed by the wrong box
        ("class-agnostic", None, 4): 0.5, ("class-agnostic", 1, 4): 0.5,
    }
    for key, value in expected.items():
        assert got[key] == pytest.approx(value), key
    # rank decay 0.5: [box .90, pen .60, box .35, box .1625]: both objects in the first two
    decayed = {(r["nms"], r["rank_decay"], r["keep"]): r["mapg"] for r in table
               if r["rank_decay"] is not None}
    assert decayed[("per category", 0.5, 1)] == pytest.approx(0.5)
    assert decayed[("per category", 0.5, 2)] == pytest.approx(1.0)
    assert decayed[("per category", 0.25, 4)] == pytest.approx(1.0)
    # single-object top-1 accuracy: c1 is right for object 1 whatever the setting
    assert all(r["accuracy"] == 1.0 for r in table)
    md = cr.sensitivity_markdown(table)
    assert "| per category | <= 1 per category | 50.0 | 100.0 | 100.0 | 100.0 |" in md
    console = cr.format_sensitivity(table).splitlines()
    assert console[0].split()[-4:] == ["1", "2", "3", "4"]
    assert console[2].startswith("  per category NMS, <= 1 per category")
    assert console[2].split()[-4:] == ["50.0", "100.0", "100.0", "100.0"]
    assert console[4].startswith("  per category NMS, rank decay 0.5")
    assert console[4].split()[-4:] == ["50.0", "100.0", "100.0", "100.0"]


def test_markdown_and_bar_chart(tmp_path):
    res = metrics.mapg([select(max_grasps=3)], GT, GT_CLASSES, GT_INSTANCES)
    rows = cr.category_rows(res, NAMES)
    md = cr.category_markdown(rows, res["mapg"], title="t", notes=["n"])
    assert "| box | 100.0 | 1 | 1 | 3 |" in md and "| pen | 0.0 | 1 | 0 | 0 |" in md
    assert "| **mAPg** | **50.0** |" in md
    png = cr.plot_category_ap(rows, res["mapg"], tmp_path / "ap.png", title="t")
    img = cv2.imread(str(png))[:, :, ::-1]
    bar = np.array([0x3B, 0x7D, 0xD8])  # the bars' colour (#3b7dd8)
    assert (np.abs(img.astype(int) - bar).sum(axis=2) < 10).sum() > 500  # the box bar at 100 %
