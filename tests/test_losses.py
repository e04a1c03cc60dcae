"""CIoU, cross-entropies, confidence loss and the weighted total against hand-computed values."""

import math

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from graspformer_jax.configs import ObjectiveConfig
from graspformer_jax.objective.losses import ciou_loss, confidence_loss, softmax_ce, total_loss
from graspformer_jax.objective.targets import LevelTargets

V_ASPECT = 4 / math.pi**2 * (math.atan(2.0) - math.atan(0.5)) ** 2

# (pred xywh, gt xywh, CIoU loss computed by hand)
CASES = [
    # identical boxes
    ((10.0, 10.0, 4.0, 2.0), (10.0, 10.0, 4.0, 2.0), 0.0),
    # equal centres, 2x2 inside 4x4: IoU 4/16, no distance, same aspect
    ((0.0, 0.0, 2.0, 2.0), (0.0, 0.0, 4.0, 4.0), 0.75),
    # disjoint: centres 4 apart, enclosing box 6 x 2 -> c^2 = 40
    ((0.0, 0.0, 2.0, 2.0), (4.0, 0.0, 2.0, 2.0), 1.0 + 16.0 / 40.0),
    # shifted by (1, 1): inter 1, union 7, rho^2 2, enclosing 3 x 3 -> c^2 18
    ((0.0, 0.0, 2.0, 2.0), (1.0, 1.0, 2.0, 2.0), 1.0 - 1.0 / 7.0 + 2.0 / 18.0),
    # equal centres, 2x1 vs 1x2: IoU 1/3, alpha = v / (2/3 + v)
    ((0.0, 0.0, 2.0, 1.0), (0.0, 0.0, 1.0, 2.0), 2.0 / 3.0 + V_ASPECT**2 / (2.0 / 3.0 + V_ASPECT)),
]


@pytest.mark.parametrize("pred,gt,expected", CASES)
def test_ciou_hand_values(pred, gt, expected):
    got = float(ciou_loss(jnp.asarray(pred), jnp.asarray(gt)))
    assert got == pytest.approx(expected, abs=2e-6)


def test_ciou_batched_shapes():
    pred = jnp.asarray([c[0] for c in CASES]).reshape(1, 5, 4)
    gt = jnp.asarray([c[1] for c in CASES]).reshape(1, 5, 4)
    got = np.asarray(ciou_loss(pred, gt))
    assert got.shape == (1, 5)
    np.testing.assert_allclose(got[0], [c[2] for c in CASES], atol=2e-6)


def _ciou_np_alpha_fixed(pw, alpha):
    """float64 CIoU of pred (0, 0, pw, 1) vs gt (0, 0, 1, 2) with alpha held constant."""
    inter = min(pw, 1.0) * 1.0
    iou = inter / (pw * 1.0 + 2.0 - inter)
    c2 = max(pw, 1.0) ** 2 + 4.0
    v = 4 / math.pi**2 * (math.atan(0.5) - math.atan(pw)) ** 2
    return 1 - iou + 0.0 / c2 + alpha * v


def test_ciou_gradient_treats_alpha_as_constant():
    pw = 2.0
    iou = 1.0 / 3.0
    alpha = V_ASPECT / (1 - iou + V_ASPECT)
    grad = jax.grad(lambda w: ciou_loss(jnp.stack([0.0, 0.0, w, 1.0]),
                                        jnp.asarray([0.0, 0.0, 1.0, 2.0])))(pw)
    h = 1e-6
    numeric = (_ciou_np_alpha_fixed(pw + h, alpha) - _ciou_np_alpha_fixed(pw - h, alpha)) / (2 * h)
    assert float(grad) == pytest.approx(numeric, rel=1e-4)


@pytest.mark.parametrize("pred", [(0.0, 0.0, 1e-8, 1.0), (0.0, 0.0, 1.0, 1e-8),
                                  (0.0, 0.0, 1e-8, 1e-8), (0.0, 0.0, 0.0, 0.0)])
@pytest.mark.parametrize("gt", [(0.5, 0.5, 2.0, 1.0), (0.0, 0.0, 0.0, 0.0)])
def test_ciou_finite_value_and_gradient_at_degenerate_sizes(pred, gt):
    f = lambda p, g: ciou_loss(p, g)  # noqa: E731
    val = f(jnp.asarray(pred), jnp.asarray(gt))
    gp, gg = jax.grad(f, argnums=(0, 1))(jnp.asarray(pred), jnp.asarray(gt))
    assert np.isfinite(float(val))
    assert np.all(np.isfinite(np.asarray(gp))) and np.all(np.isfinite(np.asarray(gg)))


def _log_softmax_np(x):
    x = x - x.max(axis=-1, keepdims=True)
    return x - np.log(np.exp(x).sum(axis=-1, keepdims=True))


def test_softmax_ce_matches_numpy():
    rng = np.random.default_rng(0)
    logits = rng.normal(0, 3, (4, 5, 18))
    labels = rng.integers(0, 18, (4, 5))
    ref = -np.take_along_axis(_log_softmax_np(logits), labels[..., None], -1)[..., 0]
    got = softmax_ce(jnp.asarray(logits, jnp.float32), jnp.asarray(labels))
    np.testing.assert_allclose(np.asarray(got), ref, rtol=1e-5, atol=1e-5)
    eps = 0.1
    soft = np.full(logits.shape, eps / 18) + (1 - eps) * np.eye(18)[labels]
    ref_smooth = -(soft * _log_softmax_np(logits)).sum(-1)
    got_smooth = softmax_ce(jnp.asarray(logits, jnp.float32), jnp.asarray(labels), eps)
    np.testing.assert_allclose(np.asarray(got_smooth), ref_smooth, rtol=1e-5, atol=1e-5)


def test_confidence_bce_and_focal_match_numpy():
    x = np.array([-3.0, -0.5, 0.0, 2.0, 4.0])
    y = np.array([0.0, 1.0, 0.0, 1.0, 0.0])
    p = 1 / (1 + np.exp(-x))
    bce = -(y * np.log(p) + (1 - y) * np.log(1 - p))
    got = confidence_loss(jnp.asarray(x), jnp.asarray(y), ObjectiveConfig(pos_conf_weight=2.0))
    np.testing.assert_allclose(np.asarray(got), bce * np.where(y > 0, 2.0, 1.0), rtol=1e-5)
    pt = np.where(y > 0, p, 1 - p)
    at = np.where(y > 0, 0.25, 0.75)
    focal = at * (1 - pt) ** 2 * bce
    got = confidence_loss(jnp.asarray(x), jnp.asarray(y), ObjectiveConfig(conf_loss="focal"))
    np.testing.assert_allclose(np.asarray(got), focal, rtol=1e-5)


@flax.struct.dataclass
class _Head:  # stand-in with GraspHeadOutput's fields
    confidence: jnp.ndarray
    box: jnp.ndarray
    angle: jnp.ndarray
    category: jnp.ndarray


def _decode(raw, stride, anchor):  # the contract's decode_box formula
    rows = jnp.arange(raw.shape[-3])[:, None]
    cols = jnp.arange(raw.shape[-2])[None, :]
    x = (cols + jax.nn.sigmoid(raw[..., 0])) * stride
    y = (rows + jax.nn.sigmoid(raw[..., 1])) * stride
    wh = anchor * jnp.exp(jnp.clip(raw[..., 2:], -6, 6))
    return jnp.concatenate([x[..., None], y[..., None], wh], -1)


def _one_level_case():
    """1 image, 2x2 cells of stride 8, anchor 32; cell (0, 1) positive."""
    conf = jnp.asarray([[[0.0, 2.0], [-1.0, 0.0]]])
    box = jnp.zeros((1, 2, 2, 4))  # decodes to centres (4 + 8 col, 4 + 8 row), size 32 x 32
    angle = jnp.zeros((1, 2, 2, 3)).at[0, 0, 1].set(jnp.asarray([0.0, math.log(2.0), 0.0]))
    category = jnp.zeros((1, 2, 2, 2))
    pos = jnp.asarray([[[0.0, 1.0], [0.0, 0.0]]])
    targets = LevelTargets(
        positive=pos,
        cell_weight=jnp.ones((1, 2, 2)),
        box=jnp.zeros((1, 2, 2, 4)).at[0, 0, 1].set(jnp.asarray([12.0, 4.0, 32.0, 32.0])),
        angle_bin=jnp.zeros((1, 2, 2), jnp.int32).at[0, 0, 1].set(1),
        category=jnp.zeros((1, 2, 2), jnp.int32),
        grasp_index=jnp.full((1, 2, 2), -1, jnp.int32).at[0, 0, 1].set(0),
    )
    return {"s8": _Head(conf, box, angle, category)}, {"s8": targets}, conf, pos


def test_total_loss_hand_values():
    outputs, targets, conf, pos = _one_level_case()
    cfg = ObjectiveConfig()
    loss, terms = total_loss(outputs, targets, cfg, anchor_scale=4.0, decode_fn=_decode)
    x = np.asarray(conf, np.float64)
    y = np.asarray(pos, np.float64)
    bce = np.mean(np.log1p(np.exp(-x)) * y + np.log1p(np.exp(x)) * (1 - y))
    assert float(terms["box"]) == pytest.approx(0.0, abs=1e-6)  # exact box
    assert float(terms["angle"]) == pytest.approx(-math.log(2 / 4), rel=1e-5)  # p = 2 / (1+2+1)
    assert float(terms["class"]) == pytest.approx(math.log(2), rel=1e-5)
    assert float(terms["conf"]) == pytest.approx(bce, rel=1e-5)
    assert float(terms["n_pos"]) == 1.0
    expected = 0.25 * math.log(2) + 0.5 * math.log(2) + 1.0 * bce
    assert float(loss) == pytest.approx(expected, rel=1e-5)
    assert float(terms["total"]) == pytest.approx(expected, rel=1e-5)
    _, terms_p = total_loss(outputs, targets, ObjectiveConfig(conf_normalizer="positives"),
                            anchor_scale=4.0, decode_fn=_decode)
    assert float(terms_p["conf"]) == pytest.approx(4 * bce, rel=1e-5)  # summed over 4 cells / 1


def test_hard_negative_weight_scales_only_the_marked_cells_confidence_term():
    outputs, targets, conf, pos = _one_level_case()
    marked = targets["s8"].replace(hard_negative=jnp.asarray([[[0.0, 0.0], [1.0, 0.0]]]))
    x = np.asarray(conf, np.float64)[0]
    y = np.asarray(pos, np.float64)[0]
    bce = np.log1p(np.exp(-x)) * y + np.log1p(np.exp(x)) * (1 - y)  # (2, 2) per cell
    weights = np.array([[1.0, 1.0], [3.0, 1.0]])  # cell (1, 0) counts 3 times, the mean stays /4
    _, terms = total_loss(outputs, {"s8": marked}, ObjectiveConfig(hard_negative_weight=3.0),
                          anchor_scale=4.0, decode_fn=_decode)
    assert float(terms["conf"]) == pytest.approx(np.sum(bce * weights) / 4, rel=1e-5)
    _, same = total_loss(outputs, {"s8": marked}, ObjectiveConfig(), anchor_scale=4.0,
                         decode_fn=_decode)  # weight 1: the marks change nothing
    assert float(same["conf"]) == pytest.approx(np.mean(bce), rel=1e-5)
    with pytest.raises(ValueError, match="hard_negative_weight"):
        ObjectiveConfig(hard_negative_weight=-1.0)


def test_total_loss_no_positives_is_finite_and_masks_weight():
    outputs, targets, conf, _ = _one_level_case()
    empty = targets["s8"].replace(positive=jnp.zeros((1, 2, 2)),
                                  cell_weight=jnp.asarray([[[1.0, 0.0], [0.0, 0.0]]]))
    loss, terms = total_loss(outputs, {"s8": empty}, ObjectiveConfig(), anchor_scale=4.0,
                             decode_fn=_decode)
    assert float(terms["box"]) == 0.0 and float(terms["angle"]) == 0.0
    assert float(terms["conf"]) == pytest.approx(math.log(2), rel=1e-5)  # only cell (0, 0)
    grads = jax.grad(lambda o: total_loss(o, {"s8": empty}, ObjectiveConfig(), anchor_scale=4.0,
                                          decode_fn=_decode)[0])(outputs)
    assert all(np.all(np.isfinite(np.asarray(g))) for g in jax.tree_util.tree_leaves(grads))


def test_total_loss_rejects_mismatched_levels():
    outputs, targets, _, _ = _one_level_case()
    with pytest.raises(ValueError, match="levels"):
        total_loss(outputs, {"s16": targets["s8"]}, ObjectiveConfig(), anchor_scale=4.0,
                   decode_fn=_decode)


def test_default_decode_is_the_models_decode_box():
    outputs, targets, _, _ = _one_level_case()
    a = total_loss(outputs, targets, ObjectiveConfig(), anchor_scale=4.0)[0]
    b = total_loss(outputs, targets, ObjectiveConfig(), anchor_scale=4.0, decode_fn=_decode)[0]
    assert float(a) == pytest.approx(float(b), rel=1e-6)


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="level_assignment"):
        ObjectiveConfig(level_assignment="nearest")
    with pytest.raises(ValueError, match="conf_loss"):
        ObjectiveConfig(conf_loss="mse")
    with pytest.raises(ValueError, match="box_weight"):
        ObjectiveConfig(box_weight=-1.0)
