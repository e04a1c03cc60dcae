"""Detection pictures people can read: rendered at the source image's resolution.

One figure (:func:`detection_figure`), used by ``experiments.eval`` (best / worst images) and
``experiments.predict --viz``::

    +---------------------------+---------------------------+----+
    | detections on the source  | graspable-score heatmap   | cb |   cb: colour bar
    +--------------+------------+---------------------------+----+
    | zoomed inset | legend                                      |
    +--------------+---------------------------------------------+

* Predictions: jaw plates thick, opening edges thin. One-class models: every grasp with red
  plates and blue opening edges; multi-class models: every grasp in its predicted category's
  colour (:func:`category_colours`: distinct within a picture, named in the legend) and
  labelled with the category name. The top-1 grasp keeps those colours and stands out by a
  wide white halo and a larger label; every label starts with the rank (``#1``, ``#2``, ...).
* The heatmap's colours and colour bar always run from 0 to 1, so one colour is one score in
  every picture.
* The legend explains only what the picture draws (its swatches in the colours drawn).
* Labels (rank, category, score) sit outside the rectangles, at the first of a ring of places
  around each one that overlaps no rectangle and no earlier label (:func:`place_label`); a
  thin leader line joins a label to its grasp.
* Ground truth: grasp rectangles thin green (one object) or thin white, half transparent
  (scenes, where they are dense); object boxes dashed in their category's colour with its name.
* The inset enlarges the object of the top-1 grasp (its ground-truth box, or the extent of
  the ground truth and the shown predictions).

Images are (H, W, 3) uint8 RGB; grasps ``(K, 5|7)`` rows ``[x, y, w, h, theta, class, score]``
in the image's pixels, ranked.
"""

from __future__ import annotations

import cv2
import numpy as np

from graspformer_jax.geometry import grasps_to_rectangles, transform_grasps
from graspformer_jax.viz import heatmap_in_source, heatmap_overlay

OTHER_COLOUR = (30, 110, 255)    # RGB: opening edges of a one-class model's grasps
JAW_COLOUR = (230, 30, 30)       # RGB: jaw plates of a one-class model's grasps
HALO_WIDTH = 4                   # px the white halo of the top-1 grasp adds to each edge's width
TOP1_LABEL_SCALE = 1.25          # the top-1 grasp's label, against the others'
GT_COLOUR = (40, 200, 40)        # RGB: ground-truth grasps (one object)
SCENE_GT_COLOUR = (255, 255, 255)  # RGB: ground-truth grasps in scenes (half transparent)
FONT = cv2.FONT_HERSHEY_SIMPLEX
INSET_SIDE_MIN = 48              # source pixels: the smallest region an inset shows
COLOUR_BAR_WIDTH = 80
NOTE_SCALE = 0.5                 # font scale of the legend's status lines (wrapped to fit)


#: Well separated RGB colours for categories (no greens: the ground truth is green).
CATEGORY_PALETTE = (
    (230, 25, 75), (0, 130, 200), (255, 225, 25), (245, 130, 48), (145, 30, 180),
    (70, 240, 240), (240, 50, 230), (250, 190, 212), (0, 128, 128), (170, 110, 40),
    (128, 0, 0), (0, 0, 128), (128, 128, 0), (255, 215, 180),
)


def category_colours(categories) -> dict[int, tuple[int, int, int]]:
    """A colour per category id for one picture: the palette in order of the sorted ids, so
    the categories of a picture never share a colour (up to 14; then it repeats)."""
    ids = sorted({int(c) for c in categories})
    return {c: CATEGORY_PALETTE[k % len(CATEGORY_PALETTE)] for k, c in enumerate(ids)}


def _text_size(text: str, scale: float, thickness: int) -> tuple[int, int, int]:
    (w, h), base = cv2.getTextSize(text, FONT, scale, thickness)
    return w, h, base


def put_text(image, text: str, org, scale: float = 0.5, colour=(255, 255, 255),
             outline=(0, 0, 0), thickness: int = 1) -> None:
    """Text with a dark outline (readable on any background); ``org`` the baseline start."""
    org = (int(org[0]), int(org[1]))
    if outline is not None:
        cv2.putText(image, text, org, FONT, scale, outline, thickness + 2, cv2.LINE_AA)
    cv2.putText(image, text, org, FONT, scale, colour, thickness, cv2.LINE_AA)


def wrap_text(text: str, width: int, scale: float, thickness: int = 1) -> list[str]:
    """``text`` broken at spaces into lines no wider than ``width`` pixels in :data:`FONT`
    at ``scale`` (a single word wider than that stays whole, on its own line)."""
    lines: list[str] = []
    for word in str(text).split():
        joined = f"{lines[-1]} {word}" if lines else word
        if lines and _text_size(joined, scale, thickness)[0] <= width:
            lines[-1] = joined
        else:
            lines.append(word)
    return lines or [""]


def fit_scale(text: str, width: int, scale: float, thickness: int = 1,
              smallest: float = 0.3) -> float:
    """The largest font scale <= ``scale`` (steps of 0.05, not below ``smallest``) at which
    ``text`` is at most ``width`` pixels wide."""
    while scale > smallest and _text_size(text, scale, thickness)[0] > width:
        scale = round(scale - 0.05, 2)
    return max(scale, smallest)


def boxed_text(image, text: str, org, scale: float = 0.5) -> None:
    """White text on a filled black box (in place; ``org`` the box's top-left corner): one
    clean rendering on any background (an outline alone reads as a doubled label on light
    images)."""
    tw, th, base = _text_size(text, scale, 1)
    x, y = int(org[0]), int(org[1])
    cv2.rectangle(image, (x, y), (x + tw + 6, y + th + base + 6), (0, 0, 0), -1)
    put_text(image, text, (x + 3, y + th + 3), scale, outline=None)


def _line(image, p, q, colour, thickness: int) -> None:
    cv2.line(image, (int(round(p[0])), int(round(p[1]))), (int(round(q[0])), int(round(q[1]))),
             colour, thickness, cv2.LINE_AA)


def draw_rectangle(image, grasp, *, colour, jaw_colour=None, thickness: int = 1,
                   halo: bool = False) -> None:
    """One grasp in place: opening edges (corners 0-1, 2-3) ``thickness`` wide, jaw plates
    (1-2, 3-0) twice as wide in ``jaw_colour`` (default ``colour``); ``halo`` outlines it
    in white first."""
    p = grasps_to_rectangles(np.asarray(grasp, np.float64)[None, :5])[0]
    jaw = colour if jaw_colour is None else jaw_colour
    if halo:
        for a, b in ((0, 1), (2, 3)):
            _line(image, p[a], p[b], (255, 255, 255), thickness + HALO_WIDTH)
        for a, b in ((1, 2), (3, 0)):
            _line(image, p[a], p[b], (255, 255, 255), 2 * thickness + HALO_WIDTH)
    for a, b in ((0, 1), (2, 3)):
        _line(image, p[a], p[b], colour, thickness)
    for a, b in ((1, 2), (3, 0)):
        _line(image, p[a], p[b], jaw, 2 * thickness)


def draw_dashed_box(image, box, colour, thickness: int = 2, dash: int = 8) -> None:
    """An axis-aligned ``(x0, y0, x1, y1)`` box with dashed edges, in place."""
    x0, y0, x1, y1 = (float(v) for v in box)
    corners = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
    for (ax, ay), (bx, by) in zip(corners, corners[1:] + corners[:1], strict=True):
        length = max(np.hypot(bx - ax, by - ay), 1e-9)
        n = max(1, int(length // (2 * dash)))
        for k in range(n + 1):
            t0, t1 = (2 * k * dash) / length, min((2 * k + 1) * dash / length, 1.0)
            if t0 >= 1.0:
                break
            _line(image, (ax + t0 * (bx - ax), ay + t0 * (by - ay)),
                  (ax + t1 * (bx - ax), ay + t1 * (by - ay)), colour, thickness)


# ----------------------------------------------------------------------------- labels


def _candidate_origins(bbox, tw: int, th: int, gap: int) -> list[tuple[int, int]]:
    """Top-left corners of label boxes in a ring around ``bbox`` (x0, y0, x1, y1), nearest
    first: above, below, right, left, the four corners, then the same twice as far."""
    x0, y0, x1, y1 = bbox
    cx = (x0 + x1) / 2
    cy = (y0 + y1) / 2
    out = []
    for far in (gap, 3 * gap + th):
        out += [(cx - tw / 2, y0 - far - th), (cx - tw / 2, y1 + far),
                (x1 + far, cy - th / 2), (x0 - far - tw, cy - th / 2),
                (x1 + far, y0 - far - th), (x0 - far - tw, y0 - far - th),
                (x1 + far, y1 + far), (x0 - far - tw, y1 + far)]
    return [(int(round(x)), int(round(y))) for x, y in out]


def place_label(occupied: np.ndarray, bbox, tw: int, th: int, gap: int = 4):
    """The top-left corner of a ``tw x th`` label outside ``bbox`` on the boolean map
    ``occupied`` (rectangles and earlier labels): the first free place of the ring
    (:func:`_candidate_origins`) inside the image, else the least occupied one. The label's
    box is marked occupied. Returns ``(x, y)``."""
    h, w = occupied.shape
    best, best_cost = None, None
    for x, y in _candidate_origins(bbox, tw, th, gap):
        if x < 0 or y < 0 or x + tw > w or y + th > h:
            continue
        cost = int(occupied[y: y + th, x: x + tw].sum())
        if cost == 0:
            best = (x, y)
            break
        if best_cost is None or cost < best_cost:
            best, best_cost = (x, y), cost
    if best is None:  # nothing fits inside the image: clamp the first place
        x, y = _candidate_origins(bbox, tw, th, gap)[0]
        best = (min(max(x, 0), max(w - tw, 0)), min(max(y, 0), max(h - th, 0)))
    x, y = best
    occupied[max(y, 0): y + th, max(x, 0): x + tw] = True
    return best


def _label_text(rank: int, row, class_names) -> str:
    text = f"#{rank}"
    if class_names is not None and len(row) >= 6:
        c = int(row[5])
        text += " " + (class_names[c] if 0 <= c < len(class_names) else f"class {c}")
    if len(row) >= 7:
        text += f" {row[6]:.2f}" if row[6] >= 0.1 else f" {row[6]:.2g}"
    return text


def grasp_colours(rank: int, row, class_names, colours=None) -> tuple[tuple, tuple]:
    """(opening colour, jaw colour) of a grasp: one-class models' blue and red whatever its
    ``rank`` (1-based; the top-1 stands out by its halo and label, not by its colours); with
    ``class_names`` its category's colour in ``colours`` (default :func:`category_colours` of
    that id)."""
    if class_names is not None and len(row) >= 6:
        c = (colours or category_colours([int(row[5])])).get(int(row[5]), CATEGORY_PALETTE[0])
        return c, c
    return OTHER_COLOUR, JAW_COLOUR


def draw_predictions(image, rows, *, class_names=None, scale: float = 1.0,
                     colours=None) -> np.ndarray:
    """A copy of ``image`` with the ranked grasps ``rows`` drawn (the top-1 last, on top) and
    labelled outside the rectangles (rank, category name, score); ``colours`` maps category
    ids to colours (multi-class models)."""
    out = np.ascontiguousarray(np.array(image, np.uint8, copy=True))
    rows = np.asarray(rows, np.float64).reshape(-1, np.shape(rows)[-1] if np.size(rows) else 7)
    if not len(rows):
        return out
    if class_names is not None and colours is None and rows.shape[1] >= 6:
        colours = category_colours(rows[:, 5].astype(int))
    t = max(1, int(round(1.2 * scale)))
    rects = grasps_to_rectangles(rows[:, :5])
    occupied = np.zeros(out.shape[:2], bool)
    for p in rects:
        mask = np.zeros(out.shape[:2], np.uint8)
        cv2.fillPoly(mask, [np.round(p).astype(np.int32)], 1)
        occupied |= cv2.dilate(mask, np.ones((5, 5), np.uint8)).astype(bool)
    for rank in range(len(rows), 0, -1):
        opening, jaw = grasp_colours(rank, rows[rank - 1], class_names, colours)
        draw_rectangle(out, rows[rank - 1], colour=opening, jaw_colour=jaw,
                       thickness=t + (1 if rank == 1 else 0), halo=rank == 1)
    font = 0.45 * max(scale, 1.0)
    for rank, (row, p) in enumerate(zip(rows, rects, strict=True), start=1):
        text = _label_text(rank, row, class_names)
        size = font * (TOP1_LABEL_SCALE if rank == 1 else 1.0)
        tw, th, base = _text_size(text, size, 1)
        bbox = (p[:, 0].min(), p[:, 1].min(), p[:, 0].max(), p[:, 1].max())
        x, y = place_label(occupied, bbox, tw + 4, th + base + 4)
        anchor = (x + (tw + 4) / 2, y + (th + base + 4) / 2)
        nearest = p[np.argmin(np.hypot(p[:, 0] - anchor[0], p[:, 1] - anchor[1]))]
        colour = grasp_colours(rank, row, class_names, colours)[0]
        _line(out, anchor, nearest, colour, 1)
        cv2.rectangle(out, (x, y), (x + tw + 4, y + th + base + 4), (0, 0, 0), -1)
        cv2.rectangle(out, (x, y), (x + tw + 4, y + th + base + 4), colour, 1)
        put_text(out, text, (x + 2, y + th + 2), size, colour=(255, 255, 255), outline=None)
    return out


# ----------------------------------------------------------------------------- ground truth


def draw_ground_truth(image, grasps, *, boxes=None, box_classes=None, class_names=None,
                      scene: bool = False, colours=None) -> np.ndarray:
    """A copy of ``image`` with ground-truth grasps (thin green; ``scene``: thin white, half
    transparent) and object ``boxes`` (M, 4) xyxy dashed in their category's colour with
    its name."""
    out = np.ascontiguousarray(np.array(image, np.uint8, copy=True))
    grasps = np.asarray(grasps, np.float64).reshape(-1, 5) if np.size(grasps) else np.zeros((0, 5))
    layer = out.copy()
    for g in grasps:
        draw_rectangle(layer, g, colour=SCENE_GT_COLOUR if scene else GT_COLOUR, thickness=1)
    out = cv2.addWeighted(layer, 0.5, out, 0.5, 0) if scene else layer
    if boxes is not None and len(boxes):
        for k, box in enumerate(np.asarray(boxes, np.float64).reshape(-1, 4)):
            c = int(box_classes[k]) if box_classes is not None else 0
            colour = (colours or category_colours([c])).get(c, CATEGORY_PALETTE[0])
            draw_dashed_box(out, box, colour, 2)
            name = (class_names[c] if class_names is not None and c < len(class_names)
                    else f"class {c}")
            put_text(out, f"GT {name}", (box[0] + 3, max(box[1] - 5, 12)), 0.45, colour)
    return out


# ----------------------------------------------------------------------------- heatmap


def heatmap_panel(image, heatmap, crop_box=None) -> tuple[np.ndarray, np.ndarray]:
    """(the JET heatmap blended over ``image``, a colour bar of the same height), both from
    0 to 1 whatever the map's maximum (a faint map looks faint). ``crop_box`` places a
    heatmap of that crop into the source image."""
    h, w = image.shape[:2]
    hm = np.asarray(heatmap, np.float32)
    if crop_box is not None:
        hm = heatmap_in_source(hm, crop_box, h, w)
    return heatmap_overlay(image, hm), colour_bar(h, 1.0, "score")


def colour_bar(height: int, top_value: float, label: str) -> np.ndarray:
    """A vertical JET colour bar (``COLOUR_BAR_WIDTH`` px wide) from 0 (bottom) to
    ``top_value`` (top) with five ticks and a label."""
    bar = np.full((height, COLOUR_BAR_WIDTH, 3), 255, np.uint8)
    y0, y1 = 30, height - 12
    ramp = np.linspace(1.0, 0.0, max(y1 - y0, 2))[:, None]
    strip = cv2.applyColorMap(np.uint8(np.round(ramp * 255)), cv2.COLORMAP_JET)
    strip = cv2.cvtColor(np.repeat(strip, 16, axis=1), cv2.COLOR_BGR2RGB)
    bar[y0: y0 + len(ramp), 8:24] = strip
    for k in range(5):
        frac = k / 4
        y = int(round(y1 - frac * (y1 - y0 - 1))) - 1
        cv2.line(bar, (24, y), (29, y), (0, 0, 0), 1)
        value = frac * top_value
        text = f"{value:.2f}" if top_value >= 0.5 or value == 0 else f"{value:.2g}"
        put_text(bar, text, (31, y + 4), 0.4, (0, 0, 0), outline=None)
    put_text(bar, label, (2, 15), 0.38, (0, 0, 0), outline=None)
    return bar


# ----------------------------------------------------------------------------- inset


def inset_region(rows, gt_grasps, boxes, image_shape) -> tuple[int, int, int] | None:
    """Square ``(x0, y0, side)`` around the object of the top-1 grasp: the ground-truth box
    holding (or nearest to) its centre, else the extent of the ground-truth grasps and the
    top-1 grasp (of the shown grasps without ground truth); 25 % margin; None when that is
    most of the image (nothing to enlarge)."""
    h, w = image_shape[:2]
    rows = np.asarray(rows, np.float64).reshape(-1, np.shape(rows)[-1] if np.size(rows) else 7)
    if boxes is not None and len(boxes) and len(rows):
        b = np.asarray(boxes, np.float64).reshape(-1, 4)
        cx, cy = rows[0, 0], rows[0, 1]
        dx = np.maximum(0, np.maximum(b[:, 0] - cx, cx - b[:, 2]))
        dy = np.maximum(0, np.maximum(b[:, 1] - cy, cy - b[:, 3]))
        x0, y0, x1, y1 = b[int(np.argmin(np.hypot(dx, dy)))]
    else:
        around = (rows[:1, :5], gt_grasps) if np.size(gt_grasps) else (rows[:, :5],)
        pts = [grasps_to_rectangles(np.asarray(g, np.float64).reshape(-1, 5)[:, :5]).reshape(-1, 2)
               for g in around if np.size(g)]
        if not pts:
            return None
        p = np.concatenate(pts)
        x0, y0 = p.min(axis=0)
        x1, y1 = p.max(axis=0)
    side = max(x1 - x0, y1 - y0, INSET_SIDE_MIN) * 1.25
    if side > 0.6 * min(h, w):
        return None
    side = int(round(side))
    x = int(round((x0 + x1) / 2 - side / 2))
    y = int(round((y0 + y1) / 2 - side / 2))
    return min(max(x, 0), max(w - side, 0)), min(max(y, 0), max(h - side, 0)), side


def inset_panel(image, rows, region, side_px: int, *, gt_grasps=None, boxes=None,
                box_classes=None, class_names=None, scene: bool = False,
                colours=None) -> np.ndarray:
    """The ``region`` ``(x0, y0, side)`` of the source ``image`` enlarged to ``side_px`` and
    drawn afresh at that size (sharp lines and labels): ground truth, then predictions."""
    x, y, s = region
    crop = np.zeros((s, s, 3), np.uint8)
    part = image[max(y, 0): y + s, max(x, 0): x + s]
    crop[: part.shape[0], : part.shape[1]] = part
    big = cv2.resize(crop, (side_px, side_px), interpolation=cv2.INTER_CUBIC)
    f = side_px / s
    m = np.array([[f, 0.0, -f * x + (f - 1) / 2], [0.0, f, -f * y + (f - 1) / 2]])

    def move(g):
        g = np.asarray(g, np.float64)
        if not g.size:
            return g
        out = g.copy()
        out[:, :5] = transform_grasps(g[:, :5], m)
        return out

    b = None if boxes is None or not len(boxes) else np.asarray(boxes, np.float64) * f - \
        np.array([f * x, f * y, f * x, f * y])
    gt = np.asarray(gt_grasps if gt_grasps is not None else np.zeros((0, 5)), np.float64)
    big = draw_ground_truth(big, move(gt.reshape(-1, 5)), boxes=b, box_classes=box_classes,
                            class_names=class_names, scene=scene, colours=colours)
    big = draw_predictions(big, move(np.asarray(rows, np.float64).reshape(
        -1, np.shape(rows)[-1] if np.size(rows) else 7)), class_names=class_names,
        scale=max(1.0, min(f / 2, 2.0)), colours=colours)
    cv2.rectangle(big, (0, 0), (side_px - 1, side_px - 1), (255, 255, 255), 2)
    label = f"zoom x{f:.1f}"
    tw, th, base = _text_size(label, 0.55, 1)
    boxed_text(big, label, (4, side_px - th - base - 10), 0.55)
    return big


# ----------------------------------------------------------------------------- legend


def _legend_rect(panel, centre, colour, jaw, thickness=2, angle=0.0) -> None:
    draw_rectangle(panel, (centre[0], centre[1], 34, 14, angle), colour=colour,
                   jaw_colour=jaw, thickness=thickness)


def _legend_text(panel, text: str, x: int, y: int, scale: float = 0.45) -> int:
    """``text`` in black at ``(x, y)`` (baseline), wrapped to the panel's width; returns the
    baseline after its last line."""
    lines = wrap_text(text, panel.shape[1] - x - 12, scale)
    for k, line in enumerate(lines):
        put_text(panel, line, (x, y + 20 * k), scale, (0, 0, 0), outline=None)
    return y + 20 * (len(lines) - 1)


def legend_panel(width: int, height: int, *, rows, class_names=None, gt_boxes=None,
                 box_classes=None, scene: bool = False, notes=(), colours=None,
                 ground_truth: bool = True) -> np.ndarray:
    """White panel ``width`` wide explaining what is drawn: the predictions' edge kinds and
    ranks in their own colours (none: "no grasp drawn"), the category colours, the ground
    truth (when ``ground_truth``); then ``notes`` (status lines). Every line is wrapped to
    the width; the panel is ``height`` tall, or taller when its lines need it."""
    panel = np.full((max(height, 2000), width, 3), 255, np.uint8)
    put_text(panel, "legend", (12, 26), 0.6, (0, 0, 0), outline=None, thickness=2)
    rows = np.asarray(rows, np.float64).reshape(-1, np.shape(rows)[-1] if np.size(rows) else 7)
    y = _prediction_lines(panel, 56, rows, class_names, colours)
    if ground_truth:
        gt_colour = (150, 150, 150) if scene else GT_COLOUR
        _legend_rect(panel, (40, y - 5), gt_colour, gt_colour, thickness=1)
        y = _legend_text(panel, "ground-truth grasp" + (" (every labelled grasp, faint)"
                                                        if scene else ""), 70, y) + 28
    if gt_boxes is not None and len(gt_boxes):
        draw_dashed_box(panel, (22, y - 14, 58, y + 4), (90, 90, 90), 2, dash=5)
        y = _legend_text(panel, "ground-truth object box, dashed in its category's colour",
                         70, y) + 28
    for note in notes:
        y = _legend_text(panel, str(note), 12, y + 4, NOTE_SCALE) + 22
    return panel[: max(height, y)]


def _prediction_lines(panel, y: int, rows, class_names, colours) -> int:
    """The legend's lines on the predictions drawn (``rows``, ranked), from baseline ``y``,
    their swatches in the colours they are drawn in; returns the next line's baseline."""
    if not len(rows):
        return _legend_text(panel, "no grasp drawn", 12, y) + 28
    if class_names is not None:
        colours = colours or category_colours(rows[:, 5].astype(int))
    opening, jaw = grasp_colours(1, rows[0], class_names, colours)
    _legend_rect(panel, (40, y - 5), opening, jaw)
    y = _legend_text(panel, "prediction: thick = jaw plates (fingers), thin = opening "
                     "edges (closing direction)", 70, y) + 28
    cv2.rectangle(panel, (16, y - 19), (64, y + 9), (150, 150, 150), -1)  # shows the halo
    draw_rectangle(panel, (40, y - 5, 34, 14, 0.0), colour=opening, jaw_colour=jaw,
                   thickness=2, halo=True)
    labels = "rank, score" if class_names is None else "rank, category, score"
    more = "; #2, #3 ... the next by score" if len(rows) > 1 else ""
    y = _legend_text(panel, f"#1 the top-ranked grasp: white halo, larger label{more}; "
                     f"labels: {labels}", 70, y) + 28
    return y if class_names is None else _category_chips(panel, y, rows, class_names, colours)


def _category_chips(panel, y: int, rows, class_names, colours) -> int:
    """The legend's category colours (a chip and a name each) from baseline ``y``; returns
    the next line's baseline."""
    colours = colours or category_colours(rows[:, 5].astype(int) if len(rows) else [])
    y = _legend_text(panel, "colour = category:", 12, y) + 24
    x, width = 14, panel.shape[1]
    for c in sorted(colours):
        name = class_names[c] if c < len(class_names) else f"class {c}"
        tw = _text_size(name, 0.45, 1)[0]
        if x + tw + 40 > width:
            x, y = 14, y + 22
        cv2.rectangle(panel, (x, y - 11), (x + 16, y + 3), colours[c], -1)
        put_text(panel, name, (x + 22, y), 0.45, (0, 0, 0), outline=None)
        x += tw + 44
    return y + 28


# ----------------------------------------------------------------------------- figure


def _titled(image, text: str) -> np.ndarray:
    """``image`` under a 28 px title bar; a long title is set smaller to fit the width."""
    bar = np.full((28, image.shape[1], 3), 255, np.uint8)
    put_text(bar, text, (6, 20), fit_scale(text, image.shape[1] - 12, 0.55), (0, 0, 0),
             outline=None)
    return np.concatenate([bar, image], axis=0)


def _fit_width(image, width: int) -> np.ndarray:
    if image.shape[1] >= width:
        return image[:, :width]
    pad = np.full((image.shape[0], width - image.shape[1], 3), 255, np.uint8)
    return np.concatenate([image, pad], axis=1)


def detection_figure(image, rows, *, heatmap=None, crop_box=None, ground_truth=None,
                     gt_boxes=None, gt_box_classes=None, class_names=None, title: str = "",
                     notes=(), top_n: int = 5) -> np.ndarray:
    """The figure of the module docstring for one source ``image`` and its ranked ``rows``
    (source pixels; the first ``top_n`` shown). ``heatmap`` covers ``crop_box`` (or the whole
    image); ``ground_truth`` grasps and ``gt_boxes`` are optional. Returns uint8 RGB."""
    image = np.ascontiguousarray(np.asarray(image, np.uint8))
    rows = np.asarray(rows, np.float64).reshape(-1, np.shape(rows)[-1] if np.size(rows) else 7)
    shown = rows[:top_n]
    gt = np.zeros((0, 5)) if ground_truth is None else np.asarray(ground_truth, np.float64)
    scene = gt_boxes is not None and len(gt_boxes) > 1
    colours = None
    if class_names is not None:
        colours = category_colours(list(shown[:, 5].astype(int)) + (
            [] if gt_box_classes is None else list(np.asarray(gt_box_classes, int))))
    base = draw_ground_truth(image, gt.reshape(-1, 5), boxes=gt_boxes, box_classes=gt_box_classes,
                             class_names=class_names, scene=scene, colours=colours)
    if crop_box is not None:
        x0, y0, side = (int(v) for v in crop_box)
        cv2.rectangle(base, (x0, y0), (x0 + side - 1, y0 + side - 1), (255, 255, 255), 1)
    left = _titled(draw_predictions(base, shown, class_names=class_names, colours=colours),
                   title or f"{len(shown)} of {len(rows)} grasps")
    top = [left]
    if heatmap is not None:
        panel, bar = heatmap_panel(image, heatmap, crop_box)
        what = "confidence" if class_names is None else "confidence x category probability"
        top += [_titled(panel, f"graspable score ({what})"),
                _titled(bar, "")]
    top = np.concatenate(top, axis=1)
    h = image.shape[0]
    region = inset_region(shown, gt, gt_boxes, image.shape)
    side = min(h, top.shape[1] // 2) if region is not None else 0
    legend = legend_panel(max(top.shape[1] - side, 200), side, rows=shown,
                          class_names=class_names, gt_boxes=gt_boxes,
                          box_classes=gt_box_classes, scene=scene, notes=notes,
                          colours=colours, ground_truth=len(gt) > 0)
    bottom = [legend]
    if region is not None:
        inset = inset_panel(image, shown[:1] if scene else shown, region, side,
                            gt_grasps=gt, boxes=gt_boxes, box_classes=gt_box_classes,
                            class_names=class_names, scene=scene, colours=colours)
        pad = np.full((legend.shape[0] - side, side, 3), 255, np.uint8)
        bottom.insert(0, np.concatenate([inset, pad], axis=0))
    return np.concatenate([top, _fit_width(np.concatenate(bottom, axis=1), top.shape[1])], axis=0)
