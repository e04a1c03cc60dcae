"""Drawing tests: pixels where the rectangle's edges must be, colour maps, PNG round trips."""

import math

import cv2
import numpy as np
import pytest

from graspformer_jax import viz


def black(h=100, w=100):
    return np.zeros((h, w, 3), np.uint8)


def test_jaws_and_opening_edges_of_an_axis_aligned_grasp():
    # [50, 50, 40, 10, 0]: corners (30,45) (70,45) (70,55) (30,55); the jaws are x = 30 and 70.
    img = viz.draw_grasps(black(), [[50, 50, 40, 10, 0]], labels=False, thickness=2)
    np.testing.assert_array_equal(img[50, 70], viz.JAW_COLOUR)
    np.testing.assert_array_equal(img[50, 30], viz.JAW_COLOUR)
    np.testing.assert_array_equal(img[45, 50], viz.PRED_COLOUR)
    np.testing.assert_array_equal(img[55, 50], viz.PRED_COLOUR)
    np.testing.assert_array_equal(img[50, 50], [0, 0, 0])  # inside stays untouched


def test_jaws_turn_with_theta():
    # theta = 90 deg: the closing direction is vertical, so the jaws lie on y = 30 and y = 70.
    img = viz.draw_grasps(black(), [[50, 50, 40, 10, math.pi / 2]], labels=False, thickness=2)
    np.testing.assert_array_equal(img[30, 50], viz.JAW_COLOUR)
    np.testing.assert_array_equal(img[70, 50], viz.JAW_COLOUR)
    np.testing.assert_array_equal(img[50, 45], viz.PRED_COLOUR)


def test_drawing_copies_and_accepts_empty_and_seven_columns():
    img = black()
    assert viz.draw_grasps(img, np.zeros((0, 7))).sum() == 0
    out = viz.draw_grasps(img, [[50, 50, 40, 10, 0.3, 0, 0.9]])
    assert img.sum() == 0 and out.sum() > 0


def test_heatmap_overlay_uses_jet_ends():
    hm = np.zeros((4, 4), np.float32)
    hm[:, 2:] = 1.0
    img = viz.heatmap_overlay(black(40, 40), hm, alpha=1.0)
    low = cv2.applyColorMap(np.uint8([[0]]), cv2.COLORMAP_JET)[0, 0][::-1]
    high = cv2.applyColorMap(np.uint8([[255]]), cv2.COLORMAP_JET)[0, 0][::-1]
    np.testing.assert_array_equal(img[20, 2], low)
    np.testing.assert_array_equal(img[20, 37], high)
    base = np.full((40, 40, 3), 77, np.uint8)
    np.testing.assert_array_equal(viz.heatmap_overlay(base, hm, alpha=0.0), base)
    with pytest.raises(ValueError, match="heatmap"):
        viz.heatmap_overlay(base, np.zeros((2, 2, 2)))


def test_png_round_trip(tmp_path):
    img = np.random.default_rng(0).integers(0, 255, (64, 80, 3), dtype=np.uint8)
    path = viz.save_png(tmp_path / "sub" / "p.png", img)
    back = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(back, img)
    assert not [p for p in (tmp_path / "sub").iterdir() if p.name.endswith(".tmp")]


def test_plot_curves(tmp_path):
    path = viz.plot_curves({"loss": [(0, 3.0), (10, 2.0), (20, 1.5)], "val_accuracy": [(20, 0.4)],
                            "unused": []}, tmp_path / "curves.png", title="run")
    img = cv2.imread(str(path))
    assert img is not None and img.shape[1] == 2 * 4 * 80  # two panels of 4 in at 80 dpi
    with pytest.raises(ValueError, match="no points"):
        viz.plot_curves({"loss": []}, tmp_path / "x.png")


def test_heatmap_placed_in_the_source_crop():
    # Crop (10, -5, 20) of a 30 x 40 image: rows -5..14 (5 rows above the image), cols 10..29.
    full = viz.heatmap_in_source(np.ones((4, 4)), (10, -5, 20), 30, 40)
    assert full.shape == (30, 40)
    assert full[:15, 10:30].min() == 1.0
    assert full[15:].max() == 0.0 and full[:, :10].max() == 0.0 and full[:, 30:].max() == 0.0
