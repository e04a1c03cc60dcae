"""Detection pictures, checked on pixels: grasps in their predicted category's colour, labels
outside the rectangles, ground-truth object boxes, the legend's colour chips, the colour bar,
and a figure at the source image's resolution."""

import numpy as np
import pytest

from graspformer_jax.evaluation import pictures as P

NAMES = [f"cat{i}" for i in range(10)]
GREY = 90


def grey(h=160, w=200):
    return np.full((h, w, 3), GREY, np.uint8)


def close(pixel, colour, tol=40):
    return bool(np.all(np.abs(np.asarray(pixel, int) - np.asarray(colour, int)) <= tol))


# Two axis-aligned grasps (theta 0: the opening w runs along x, the jaw plates are the two
# vertical edges of length h at x = cx -+ w/2), ranked: class 3 first, class 7 second.
ROWS = np.array([[50, 50, 40, 16, 0.0, 3, 0.9],
                 [150, 100, 40, 16, 0.0, 7, 0.6]])


def test_grasps_take_their_predicted_category_colour():
    colours = P.category_colours([3, 7])
    assert colours[3] != colours[7]
    out = P.draw_predictions(grey(), ROWS, class_names=NAMES, colours=colours)
    # jaw plates: x = 30 / 70 for the first grasp, 130 / 170 for the second, at the centre row
    assert close(out[50, 70], colours[3], tol=10)   # top-1: thick, exact colour at its centre
    assert close(out[50, 30], colours[3], tol=10)
    assert close(out[100, 170], colours[7]) and close(out[100, 130], colours[7])
    assert not close(out[100, 170], colours[3])


def test_labels_sit_outside_the_rectangles():
    out = P.draw_predictions(grey(), ROWS, class_names=NAMES)
    default = P.category_colours([3, 7])  # without colours: the picture's own mapping
    assert close(out[50, 70], default[3], tol=10) and close(out[100, 170], default[7])
    for x, y, w, h in ROWS[:, :4]:
        # the interior, 5 px in from the edges (the top-1's white halo runs along the inside)
        inner = out[int(y - h / 2) + 5: int(y + h / 2) - 4, int(x - w / 2) + 6: int(x + w / 2) - 5]
        assert np.all(inner == GREY), "a label was drawn inside a rectangle"
    # ... but they were drawn: black label boxes and white text exist in the picture
    assert (out.sum(axis=2) == 0).any() and (out.min(axis=2) == 255).any()


def test_place_label_avoids_occupied_cells():
    occupied = np.zeros((100, 100), bool)
    occupied[40:60, 40:60] = True           # the rectangle
    occupied[20:38, 30:70] = True           # an earlier label right above it
    x, y = P.place_label(occupied.copy(), (40, 40, 59, 59), 20, 10)
    assert not occupied[y: y + 10, x: x + 20].any()
    assert y >= 60 or x >= 60 or x + 20 <= 40  # below, right or left of the rectangle


def near_white(patch) -> bool:
    return bool((np.asarray(patch).min(axis=-1) >= 200).any())


def test_one_class_top1_keeps_its_plate_and_opening_colours_and_stands_out_by_a_halo():
    rows = ROWS.copy()
    rows[:, 5] = 0
    out = P.draw_predictions(grey(), rows)
    for y, x_jaw, x_mid in ((50, 70, 50), (100, 170, 150)):  # #1, then #2
        assert close(out[y, x_jaw], P.JAW_COLOUR, tol=10)      # jaw plate
        assert close(out[y - 8, x_mid], P.OTHER_COLOUR)        # opening edge (y - h / 2)
    assert near_white(out[45:56, 73:77])       # #1: a white halo along its plate
    assert not near_white(out[95:106, 173:177])  # #2: none
    orange = (255, 140, 0)
    assert not any(close(p, orange, tol=30) for p in out.reshape(-1, 3))


def _has(panel, colour, tol=10) -> bool:
    return bool((np.abs(panel.astype(int) - np.asarray(colour)).max(axis=-1) <= tol).any())


def test_the_legend_shows_only_what_is_drawn():
    # categories: every grasp in its category's colour, so no blue / red swatch
    colours = P.category_colours([3, 7])
    legend = P.legend_panel(500, 200, rows=ROWS, class_names=NAMES, colours=colours,
                            ground_truth=False)
    assert _has(legend, colours[3]) and _has(legend, colours[7])
    assert not _has(legend, P.OTHER_COLOUR) and not _has(legend, P.JAW_COLOUR)
    # one class: the plate and opening colours that are drawn; no ground truth without any
    one = ROWS[:1].copy()
    one[:, 5] = 0
    legend = P.legend_panel(500, 200, rows=one, ground_truth=False)
    assert _has(legend, P.OTHER_COLOUR) and _has(legend, P.JAW_COLOUR)
    assert not _has(legend, P.GT_COLOUR)
    # nothing drawn: no prediction swatch at all
    empty = P.legend_panel(500, 200, rows=np.zeros((0, 7)), ground_truth=False)
    assert not _has(empty, P.OTHER_COLOUR) and not _has(empty, P.JAW_COLOUR)


def test_the_heatmap_and_its_colour_bar_always_run_from_0_to_1():
    """A faint map is not stretched to its maximum: 0.23 is drawn as 0.23 in every picture."""
    image = grey(80, 80)
    faint = np.full((8, 8), 0.23, np.float32)
    panel, bar = P.heatmap_panel(image, faint)
    np.testing.assert_array_equal(panel, P.heatmap_overlay(image, faint))
    np.testing.assert_array_equal(bar, P.colour_bar(80, 1.0, "score"))


def test_ground_truth_boxes_are_dashed_in_the_category_colour():
    colours = P.category_colours([3, 7])
    out = P.draw_ground_truth(grey(), np.zeros((0, 5)), boxes=np.array([[20, 30, 120, 90]]),
                              box_classes=np.array([7]), class_names=NAMES, colours=colours)
    top_edge = out[30, 20:120]
    on = [close(p, colours[7], tol=30) for p in top_edge]
    assert 30 < sum(on) < 80  # dashes: about half of the edge
    assert close(out[60, 70], (GREY, GREY, GREY), tol=0)  # inside untouched


def test_colour_bar_runs_from_blue_to_red():
    bar = P.colour_bar(200, 0.8, "score")
    top, bottom = bar[32, 15], bar[186, 15]
    assert top[0] > 100 and top[2] < 80       # JET high: red
    assert bottom[2] > 100 and bottom[0] < 80  # JET low: blue


def test_figure_is_at_source_resolution_with_legend_chips_and_inset():
    h, w = 300, 400
    image = grey(h, w)
    gt = np.array([[50, 50, 40, 16, 0.0], [150, 100, 40, 16, 0.0]])
    boxes = np.array([[20, 30, 90, 80], [120, 80, 190, 130]], float)
    fig = P.detection_figure(image, ROWS, heatmap=np.full((8, 8), 0.7), ground_truth=gt,
                             gt_boxes=boxes, gt_box_classes=np.array([3, 7]),
                             class_names=NAMES, title="test", notes=["top-1 correct"])
    # top row: title bar + image, detections | heatmap | colour bar; bottom row: inset | legend
    assert fig.shape == (28 + h + h, w + w + P.COLOUR_BAR_WIDTH, 3)
    left = fig[28: 28 + h, :w]
    colours = P.category_colours([3, 7])
    assert close(left[50, 70], colours[3], tol=10)  # the drawing at 1:1 source pixels
    legend = fig[28 + h:, h:]  # right of the h x h inset
    for c in (3, 7):
        assert np.all(legend == np.array(colours[c], np.uint8), axis=2).sum() >= 100  # chips
    inset = fig[28 + h:, :h]
    assert np.any(np.all(inset == np.array(colours[3], np.uint8), axis=2))  # top-1 enlarged


@pytest.mark.parametrize("n", [0, 1])
def test_figure_without_heatmap_or_predictions(n):
    fig = P.detection_figure(grey(400, 160), ROWS[:n], class_names=None)
    # the bottom row is as tall as the legend's lines (the inset, when there is one, is at
    # most half the figure's width: 80 px here), not as tall as the image; without a grasp
    # the legend says only that
    low = 50 if n == 0 else 100
    assert fig.shape[1] == 160 and 28 + 400 + low < fig.shape[0] < 28 + 400 + 400


LONG_NOTE = ("top-1 FAILED: jaccard (most overlapping ground truth: IoU 0.12, angle 3 deg off; "
             "needs IoU > 0.25 and < 30 deg on the same rectangle)")


def test_wrap_text_keeps_every_word_within_the_width():
    lines = P.wrap_text(LONG_NOTE, 300, P.NOTE_SCALE)
    assert len(lines) > 1 and " ".join(lines) == LONG_NOTE
    assert all(P._text_size(line, P.NOTE_SCALE, 1)[0] <= 300 for line in lines)


def test_long_status_line_stays_inside_the_figure():
    # a Cornell-sized worst-case figure without a heatmap: the legend beside the inset is
    # 320 px wide, far narrower than the status line (about 940 px at one line)
    h, w = 480, 640
    fig = P.detection_figure(np.full((h, w, 3), 255, np.uint8), ROWS[:, :5],
                             ground_truth=ROWS[:1, :5] + [4, 2, 0, 0, 0.1], notes=[LONG_NOTE])
    bottom = fig[28 + h:]
    ink = bottom.min(axis=2) < 128  # black text on the white legend
    assert not ink[:, -8:].any(), "legend text runs into the figure's right edge"
    rows_with_ink = np.flatnonzero(ink[:, w // 2 + 12:].any(axis=1))
    assert rows_with_ink.max() < bottom.shape[0] - 2  # and is not cut at the bottom either


def test_long_title_is_set_to_fit():
    # the title of a figure drawn on the model input enlarged to 480 px (no source images)
    title = "cornell/01/pcd0103: top-1 failed (model input x5: source images not found)"
    fig = P.detection_figure(np.full((480, 480, 3), 255, np.uint8), ROWS[:1], title=title)
    bar = fig[:28]
    assert (bar.min(axis=2) < 128).any() and not (bar[:, -4:].min(axis=2) < 128).any()


def test_zoom_label_is_one_clean_caption_on_a_box():
    # on a light image a black outline around white text reads as a doubled label; the
    # caption sits on an opaque black box instead
    light = np.full((300, 400, 3), 220, np.uint8)
    inset = P.inset_panel(light, ROWS[:1, :5], (20, 30, 60), 240)
    label_rows = inset[150:236, 4:40]
    solid = np.flatnonzero((label_rows == 0).all(axis=(1, 2)))  # rows of black box only
    assert len(solid) >= 4, "no solid black box behind the zoom label"
    assert (label_rows[solid[0]: solid[0] + 3] == 0).all()  # its top margin, above the text
