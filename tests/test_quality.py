"""Grasp-frame box quality: the IoU against shapely's rotated-rectangle IoU, the angle-hit mass,
the size term, and the IoU-aware confidence target and grasp-frame CIoU inside total_loss."""

import math

import jax.numpy as jnp
import numpy as np
import pytest

from graspformer_jax import configs as C
from graspformer_jax import geometry
from graspformer_jax.configs import ObjectiveConfig
from graspformer_jax.objective import quality
from graspformer_jax.objective.losses import ciou_loss, total_loss
from graspformer_jax.objective.targets import LevelTargets


def test_grasp_frame_iou_is_the_rotated_iou_at_equal_angles():
    rng = np.random.default_rng(0)
    for _ in range(200):
        g = np.array([rng.uniform(20, 40), rng.uniform(20, 40), rng.uniform(5, 30),
                      rng.uniform(3, 15), rng.uniform(-np.pi / 2, np.pi / 2)])
        p = g.copy()
        p[:2] += rng.normal(0, 5, 2)
        p[2:4] *= rng.uniform(0.5, 1.6, 2)
        expected = geometry.iou(p, g)  # exact polygon IoU (shapely), float64
        pred, gt = quality.grasp_frame(jnp.asarray(p[:4], jnp.float32), jnp.asarray(g, jnp.float32))
        assert float(quality.aligned_iou(pred, gt)) == pytest.approx(expected, abs=1e-4)


def test_angle_hit_probability_and_size_by_hand():
    logits = jnp.zeros((18,))
    # 10 deg bins, tolerance 30 deg: the target bin and two either side (circularly)
    assert float(quality.angle_hit_probability(logits, jnp.asarray(0))) == pytest.approx(5 / 18)
    peaked = jnp.zeros((18,)).at[17].set(10.0)  # bin 17 is next to bin 0 across the wrap
    assert float(quality.angle_hit_probability(peaked, jnp.asarray(0))) > 0.99
    assert float(quality.angle_hit_probability(peaked, jnp.asarray(5))) < 0.01
    got = quality.log_size_l1(jnp.asarray([0.0, 0.0, 20.0, 5.0]),
                              jnp.asarray([1.0, 1.0, 10.0, 5.0]))
    assert float(got) == pytest.approx(math.log(2.0), rel=1e-5)


def _decode(raw, stride, anchor):
    return raw  # the test gives pixel boxes directly


class _Head:
    def __init__(self, confidence, box, angle, category):
        self.confidence, self.box, self.angle, self.category = confidence, box, angle, category


def _case(pred_box, grasp):
    """One level of 1 x 2 cells; cell 0 positive with the given grasp; cell 1 negative."""
    box = jnp.asarray([[[pred_box, [0.0, 0.0, 1.0, 1.0]]]], jnp.float32)
    outputs = {"s8": _Head(jnp.zeros((1, 1, 2)), box, jnp.zeros((1, 1, 2, 18)),
                           jnp.zeros((1, 1, 2, 1)))}
    g = jnp.asarray([[[grasp, [0.0] * 5]]], jnp.float32)
    targets = {"s8": LevelTargets(
        positive=jnp.asarray([[[1.0, 0.0]]]), cell_weight=jnp.ones((1, 1, 2)),
        box=g[..., :4], angle_bin=jnp.zeros((1, 1, 2), jnp.int32),
        category=jnp.zeros((1, 1, 2), jnp.int32), grasp_index=jnp.asarray([[[0, -1]]]),
        grasp=g)}
    return outputs, targets


def test_iou_confidence_target_in_the_loss():
    grasp = [10.0, 10.0, 8.0, 4.0, 0.0]
    half = [10.0, 10.0, 4.0, 4.0]  # IoU 0.5 with the grasp
    outputs, targets = _case(half, grasp)
    binary = total_loss(outputs, targets, ObjectiveConfig(), anchor_scale=1.0,
                        decode_fn=_decode)[1]
    soft = total_loss(outputs, targets, ObjectiveConfig(conf_target="iou"), anchor_scale=1.0,
                      decode_fn=_decode)[1]
    log2 = math.log(2.0)  # BCE at logit 0 is log 2 for any target in [0, 1]
    assert float(binary["conf"]) == pytest.approx(log2, rel=1e-5)
    assert float(soft["conf"]) == pytest.approx(log2, rel=1e-5)
    outputs["s8"].confidence = jnp.asarray([[[2.0, -2.0]]])  # now the target matters
    binary = total_loss(outputs, targets, ObjectiveConfig(), anchor_scale=1.0,
                        decode_fn=_decode)[1]
    soft = total_loss(outputs, targets, ObjectiveConfig(conf_target="iou"), anchor_scale=1.0,
                      decode_fn=_decode)[1]

    def bce(x, t):
        return math.log1p(math.exp(-x)) * t + math.log1p(math.exp(x)) * (1 - t)

    assert float(binary["conf"]) == pytest.approx((bce(2, 1) + bce(-2, 0)) / 2, rel=1e-5)
    assert float(soft["conf"]) == pytest.approx((bce(2, 0.5) + bce(-2, 0)) / 2, rel=1e-5)
    angle = total_loss(outputs, targets, ObjectiveConfig(conf_target="iou_angle"),
                       anchor_scale=1.0, decode_fn=_decode)[1]
    q = 0.5 * 5 / 18  # uniform angle logits: 5 of 18 bins within 30 deg
    assert float(angle["conf"]) == pytest.approx((bce(2, q) + bce(-2, 0)) / 2, rel=1e-5)
    assert float(soft["size"]) == pytest.approx(math.log(2.0), rel=1e-5)
    sized = total_loss(outputs, targets, ObjectiveConfig(size_weight=2.0), anchor_scale=1.0,
                       decode_fn=_decode)
    assert float(sized[0] - binary["total"]) == pytest.approx(2 * math.log(2.0), rel=1e-5)


def test_grasp_frame_ciou():
    # A grasp at 90 deg: its opening w runs along the image's y axis. A prediction shifted by 2
    # px along image x is shifted along the jaws (h) in the grasp's frame.
    grasp = [10.0, 10.0, 8.0, 4.0, math.pi / 2]
    pred = [12.0, 10.0, 8.0, 4.0]
    outputs, targets = _case(pred, grasp)
    image = total_loss(outputs, targets, ObjectiveConfig(), anchor_scale=1.0,
                       decode_fn=_decode)[1]
    frame = total_loss(outputs, targets, ObjectiveConfig(box_frame="grasp"), anchor_scale=1.0,
                       decode_fn=_decode)[1]
    along_x = ciou_loss(jnp.asarray([2.0, 0.0, 8.0, 4.0]), jnp.asarray([0.0, 0.0, 8.0, 4.0]))
    along_y = ciou_loss(jnp.asarray([0.0, 2.0, 8.0, 4.0]), jnp.asarray([0.0, 0.0, 8.0, 4.0]))
    assert float(image["box"]) == pytest.approx(float(along_x), rel=1e-5)
    assert float(frame["box"]) == pytest.approx(float(along_y), rel=1e-4)
    assert float(along_y) > float(along_x)  # the jaw direction is the tighter one


def test_objective_keys_reach_the_config():
    cfg = C.build_config("default", ["objective.conf_target=iou_angle",
                                     "objective.box_frame=grasp", "objective.size_weight=0.5"])
    assert (cfg.objective.conf_target, cfg.objective.box_frame, cfg.objective.size_weight) == (
        "iou_angle", "grasp", 0.5)
    assert C.build_config("default", ["objective.conf_target=iou_any"]).objective.conf_target \
        == "iou_any"
    with pytest.raises(C.ConfigError, match="conf_target"):
        C.build_config("default", ["objective.conf_target=quality"])


def test_best_iou_any_grasp_against_shapely():
    """Each cell's target, by hand in float64: shapely's IoU of the cell's box, turned to each
    labelled grasp's angle, with every real grasp within 30 deg of the cell's best angle bin's
    centre; the largest, or 0. Padded rows never count."""
    rng = np.random.default_rng(1)
    n_bins, n_cells, n_grasps = 18, 40, 6
    grasps = np.column_stack([rng.uniform(30, 70, n_grasps), rng.uniform(30, 70, n_grasps),
                              rng.uniform(8, 30, n_grasps), rng.uniform(4, 12, n_grasps),
                              rng.uniform(-np.pi / 2, np.pi / 2, n_grasps)])
    real = np.array([1, 1, 1, 1, 1, 0], np.float32)  # the last row is padding
    source = grasps[rng.integers(0, n_grasps, n_cells)]
    boxes = source[:, :4] + np.column_stack([rng.normal(0, 4, (n_cells, 2)),
                                             rng.normal(0, 3, (n_cells, 2))])
    boxes[:, 2:] = np.abs(boxes[:, 2:]) + 1.0
    logits = rng.normal(0, 1, (n_cells, n_bins))
    got = quality.best_iou_any_grasp(
        jnp.asarray(boxes[None, None], jnp.float32), jnp.asarray(logits[None, None], jnp.float32),
        jnp.asarray(grasps[None], jnp.float32), jnp.asarray(real[None]))[0, 0]
    theta = geometry.bin_to_angle(np.argmax(logits, axis=-1), n_bins)
    for c in range(n_cells):
        best = 0.0
        for g, is_real in zip(grasps, real, strict=True):
            diff = abs((theta[c] - g[4] + np.pi / 2) % np.pi - np.pi / 2)
            if is_real and diff < np.radians(30):
                best = max(best, geometry.iou(np.append(boxes[c], g[4]), g))
        assert float(got[c]) == pytest.approx(best, abs=1e-4), c
    assert 0 < int((np.asarray(got) > 0).sum()) < n_cells  # both cases occur


def test_iou_any_target_takes_the_best_fitting_grasp_of_the_image():
    """The cell is assigned grasp A (its box has IoU 0.5 with A) but its box is grasp B: "iou"
    teaches 0.5, "iou_any" 1; with B 90 deg from the predicted angle, "iou_any" is A's 0.5."""
    a = [10.0, 10.0, 8.0, 4.0, 0.0]
    b = [10.0, 10.0, 4.0, 4.0, 0.0]
    outputs, targets = _case(b[:4], a)
    outputs["s8"].confidence = jnp.asarray([[[2.0, -2.0]]])
    angle = np.full((1, 1, 2, 18), -5.0, np.float32)
    angle[..., 9] = 5.0  # best bin 9: centre +5 deg, within 30 deg of both grasps' 0
    outputs["s8"].angle = jnp.asarray(angle)

    def conf(target, b_theta):
        image = jnp.asarray([[a, [*b[:4], b_theta], [0.0] * 5]], jnp.float32)
        t = {"s8": targets["s8"].replace(image_grasps=image,
                                         image_real=jnp.asarray([[1.0, 1.0, 0.0]]))}
        return float(total_loss(outputs, t, ObjectiveConfig(conf_target=target),
                                anchor_scale=1.0, decode_fn=_decode)[1]["conf"])

    def bce(x, t):
        return math.log1p(math.exp(-x)) * t + math.log1p(math.exp(x)) * (1 - t)

    assert conf("iou", 0.0) == pytest.approx((bce(2, 0.5) + bce(-2, 0)) / 2, rel=1e-5)
    assert conf("iou_any", 0.0) == pytest.approx((bce(2, 1.0) + bce(-2, 0)) / 2, rel=1e-5)
    assert conf("iou_any", math.pi / 2) == pytest.approx((bce(2, 0.5) + bce(-2, 0)) / 2,
                                                         rel=1e-5)
    with pytest.raises(ValueError, match="iou_any.*needs the image's grasps"):
        total_loss(outputs, targets, ObjectiveConfig(conf_target="iou_any"), anchor_scale=1.0,
                   decode_fn=_decode)
