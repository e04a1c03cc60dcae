"""Test-time augmentation: spec parsing, view matrices against exact pixel operations and the
grasp transform, an equivariant fake detector whose views must all agree after mapping back,
and the vote / max / mean fusions on hand-made candidates."""

import cv2
import numpy as np
import pytest

from graspformer_jax import geometry
from graspformer_jax.inference import DecodeSettings, tta

S = 32


def test_parse_spec():
    spec = tta.parse_spec("flip,rot90")
    assert len(spec.views) == 8 and spec.fusion == "vote" and not spec.mean_boxes
    assert spec.views[0] == (False, False, 0.0)  # the identity first
    assert len(tta.parse_spec("rot90,rot90").views) == 4
    assert len(tta.parse_spec("rot6").views) == 6
    spec = tta.parse_spec("flip+max+mean")
    assert spec.fusion == "max" and spec.mean_boxes and len(spec.views) == 2
    for bad, msg in (("", "no view group"), ("spin", "unknown view group"),
                     ("flip+best", "unknown option")):
        with pytest.raises(ValueError, match=msg):
            tta.parse_spec(bad)


def test_views_are_exact_pixel_operations():
    rng = np.random.default_rng(0)
    images = rng.integers(0, 255, (2, S, S, 3), dtype=np.uint8)
    flip = tta.apply_view(images, tta.view_matrix((True, False, 0.0), S))
    np.testing.assert_array_equal(flip, images[:, :, ::-1])
    vflip = tta.apply_view(images, tta.view_matrix((False, True, 0.0), S))
    np.testing.assert_array_equal(vflip, images[:, ::-1])
    rot = tta.apply_view(images, tta.view_matrix((False, False, 90.0), S))
    # 90 deg counter-clockwise on screen: np.rot90 over the (row, col) axes
    np.testing.assert_array_equal(rot, np.rot90(images, 1, axes=(1, 2)))


def _draw(grasp, size=S):
    image = np.zeros((size, size, 3), np.uint8)
    corners = geometry.grasps_to_rectangles(np.asarray(grasp, float)[None])[0]
    cv2.fillPoly(image, [np.round(corners).astype(np.int32)], (255, 255, 255))
    return image


@pytest.mark.parametrize("view", [(True, False, 0.0), (False, True, 90.0), (True, False, 270.0),
                                  (False, False, 20.0)])
def test_view_matrix_moves_grasps_with_the_image(view):
    g = np.array([[13.0, 15.0, 14.0, 5.0, np.radians(30.0)]])
    m = tta.view_matrix(view, S)
    warped = tta.apply_view(_draw(g[0])[None], m)[0]
    expect = _draw(geometry.transform_grasps(g, m)[0])
    both = (warped[..., 0] > 127) & (expect[..., 0] > 127)
    either = (warped[..., 0] > 127) | (expect[..., 0] > 127)
    assert both.sum() / either.sum() > 0.7  # the same rectangle, up to rasterisation


class BlobDetector:
    """An equivariant stand-in for the model: one candidate per image, the bright blob's
    centroid and principal axis, score 0.9; plus a fixed, non-equivariant decoy at (3, 6)."""

    image_size, n_classes, class_names, description = S, 1, None, "blob"
    settings = DecodeSettings(max_grasps=None)
    origin, train_data = {"step": 7}, {}

    def run_batch(self, images):
        grasps, scores = [], []
        for im in images:
            ys, xs = np.nonzero(im[..., 0] > 127)
            pts = np.stack([xs, ys], 1).astype(float)
            mean = pts.mean(0)
            evals, evecs = np.linalg.eigh(np.cov((pts - mean).T))
            axis = evecs[:, 1]
            theta = np.arctan2(-axis[1], axis[0])  # counter-clockwise on screen
            grasps.append([[mean[0], mean[1], 14.0, 5.0, theta], [3.0, 6.0, 6.0, 3.0, 0.0]])
            scores.append([0.9, 0.95])
        n = len(images)
        return {"grasps": np.array(grasps, np.float32), "scores": np.array(scores, np.float32),
                "classes": np.zeros((n, 2), np.int32), "heatmap": np.zeros((n, S // 8, S // 8))}


def test_views_agree_after_mapping_back():
    g = np.array([13.0, 15.0, 14.0, 5.0, np.radians(30.0)])
    image = _draw(g)[None]
    wrapped = tta.with_tta(BlobDetector(), "flip,rot90")
    rows, _ = wrapped.detect_batch(image)
    top = rows[0][0]
    # every view found the blob at the same place after mapping back: the vote is unanimous
    assert top[6] == pytest.approx(0.9, abs=1e-6)
    assert geometry.iou(top[:5], g) > 0.7
    assert np.degrees(geometry.angle_difference(top[4], g[4])) < 5
    # the decoy sits at (3, 6) in every view, i.e. at 8 different places once mapped back:
    # one vote in 8, so it ranks below the blob (single pass: the decoy is the top-1)
    decoys = [r for r in rows[0] if r[0] < 8 and r[1] < 8]
    assert decoys and all(r[6] < 0.2 for r in decoys)
    assert tta.with_tta(BlobDetector(), None).run_batch(image)["scores"][0, 1] == 0.95


def test_fusions_by_hand():
    a = np.array([[10.0, 10.0, 8.0, 4.0, 0.0]])
    b = np.array([[20.0, 20.0, 8.0, 4.0, 0.0]])
    b2 = np.array([[20.5, 20.0, 9.0, 4.0, 0.1]])
    grasps = [np.concatenate([a, b]), b2]
    scores = [np.array([0.9, 0.5]), np.array([0.8])]
    classes = [np.zeros(2, int), np.zeros(1, int)]
    g, s, _ = tta.fuse(grasps, scores, classes, fusion="vote")
    np.testing.assert_allclose(s, [0.45, 0.65, 0.65])  # a: (0.9 + 0) / 2; b, b2: (0.5 + 0.8) / 2
    g, s, _ = tta.fuse(grasps, scores, classes, fusion="max")
    np.testing.assert_allclose(s, [0.9, 0.5, 0.8])
    g, s, _ = tta.fuse(grasps, scores, classes, fusion="vote", mean_boxes=True)
    w = np.array([0.5, 0.8]) / 1.3
    np.testing.assert_allclose(g[1, :4], w[0] * b[0, :4] + w[1] * b2[0, :4])
    assert g[1, 4] == pytest.approx(0.5 * np.arctan2(w[1] * np.sin(0.2), w[0] + w[1] * np.cos(0.2)))
    np.testing.assert_allclose(g[0], a[0])  # alone: its own geometry
    zero = [np.zeros(2), np.zeros(1)]  # scores that underflowed: no weights, no averaging
    g, _, _ = tta.fuse(grasps, zero, classes, fusion="vote", mean_boxes=True)
    np.testing.assert_allclose(g, np.concatenate([a, b, b2]))


def test_tta_keeps_the_base_origin_and_the_per_category_cap():
    """The wrapper says which parameters it holds (eval and predict print it) and decodes
    with the base's per-category cap (one grasp per category per image on scenes)."""
    g = np.array([13.0, 15.0, 14.0, 5.0, np.radians(30.0)])
    image = _draw(g)[None]
    base = BlobDetector()
    wrapped = tta.with_tta(base, "flip")
    assert wrapped.origin == {"step": 7} and wrapped.tta == "flip"
    rows, _ = wrapped.detect_batch(image)
    assert len(rows[0]) > 1  # the blob and the decoy's two mapped-back places, one class
    decayed, _ = wrapped.detect_batch(image, DecodeSettings(max_grasps=None, rank_decay=0.5))
    np.testing.assert_allclose(decayed[0][:, 6], rows[0][:, 6] * 0.5 ** np.arange(len(rows[0])))
    capped = DecodeSettings(max_grasps=None, max_per_class=1)
    rows, _ = wrapped.detect_batch(image, capped)
    assert len(rows[0]) == 1 and geometry.iou(rows[0][0][:5], g) > 0.7
