"""GraspDetector: output structure and shapes, decode_box against hand values, jit + grad."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from graspformer_jax.configs import DetectorConfig, detector_config
from graspformer_jax.models.detector import GraspDetector, count_params, normalize_images
from graspformer_jax.models.head import GraspHeadOutput, decode_box, prior_logit


@pytest.fixture(scope="module")
def tiny():
    cfg = detector_config("swin_test")
    model = GraspDetector(cfg)
    # parameters do not depend on the image size: initialise at a small one (faster compile)
    variables = jax.jit(model.init)(jax.random.key(0), jnp.zeros((1, 64, 64, 3), jnp.uint8))
    return cfg, model, variables


@pytest.fixture(scope="module")
def outputs_224(tiny):
    _, model, variables = tiny
    images = jax.random.randint(jax.random.key(1), (2, 224, 224, 3), 0, 256).astype(jnp.uint8)
    return jax.jit(model.apply)(variables, images)


@pytest.mark.parametrize("hw", [(224, 224), (256, 320)])
def test_output_shapes(tiny, outputs_224, hw):
    cfg, model, variables = tiny
    h, w = hw
    if hw == (224, 224):  # uint8 input
        out = outputs_224
    else:  # float input, non-square: catches a height/width swap
        images = jax.random.uniform(jax.random.key(1), (2, h, w, 3), maxval=255.0)
        out = jax.jit(model.apply)(variables, images)
    assert set(out) == {"s8", "s16", "s32"}
    for level, stride in (("s8", 8), ("s16", 16), ("s32", 32)):
        o = out[level]
        assert isinstance(o, GraspHeadOutput)
        cells = (2, h // stride, w // stride)
        assert o.confidence.shape == cells
        assert o.box.shape == cells + (4,)
        assert o.angle.shape == cells + (cfg.n_angle_bins,)
        assert o.category.shape == cells + (cfg.n_classes,)
        assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree_util.tree_leaves(o))


def test_normalisation_is_imagenet():
    px = jnp.array([[[[0.485 * 255, 0.456 * 255, 0.406 * 255]]]])
    np.testing.assert_allclose(normalize_images(px), 0.0, atol=1e-6)
    px = jnp.full((1, 1, 1, 3), 255.0)
    want = (1 - np.array([0.485, 0.456, 0.406])) / np.array([0.229, 0.224, 0.225])
    np.testing.assert_allclose(np.asarray(normalize_images(px))[0, 0, 0], want, rtol=1e-5)
    u8 = jnp.array([[[[0, 128, 255]]]], jnp.uint8)
    np.testing.assert_array_equal(normalize_images(u8), normalize_images(u8.astype(jnp.float32)))


def test_initial_confidence_is_the_prior(tiny, outputs_224):
    cfg, _, _ = tiny
    p = jax.nn.sigmoid(outputs_224["s16"].confidence)
    np.testing.assert_allclose(np.median(np.asarray(p)), cfg.confidence_prior, rtol=0.3)
    assert abs(prior_logit(0.5)) < 1e-12


def test_bad_input_shapes_are_rejected(tiny):
    _, model, variables = tiny
    with pytest.raises(ValueError, match="multiples of 32"):
        model.apply(variables, jnp.zeros((1, 224, 200, 3)))
    with pytest.raises(ValueError, match=r"\(B, H, W, 3\)"):
        model.apply(variables, jnp.zeros((1, 224, 224)))


def test_decode_box_by_hand():
    raw = np.zeros((1, 2, 3, 4), np.float32)
    raw[0, 1, 2] = [np.log(3.0), -np.log(3.0), np.log(2.0), 10.0]  # sigmoid: 0.75, 0.25
    xywh = np.asarray(decode_box(jnp.asarray(raw), stride=16, anchor=64.0))
    np.testing.assert_allclose(xywh[0, 0, 0], [8.0, 8.0, 64.0, 64.0], rtol=1e-6)
    np.testing.assert_allclose(
        xywh[0, 1, 2], [(2 + 0.75) * 16, (1 + 0.25) * 16, 128.0, 64.0 * np.exp(6.0)], rtol=1e-5)


def test_named_configs():
    for name in ("swin_t", "swin_s", "swin_b", "swin_cpu", "swin_test"):
        cfg = detector_config(name)
        assert isinstance(cfg, DetectorConfig)
        assert cfg.n_angle_bins == 18 and cfg.n_classes == 1 and cfg.out_strides == (8, 16, 32)
    assert detector_config("swin_t", n_classes=31).n_classes == 31
    assert detector_config("swin_cpu", encoder="swin_test").encoder.embed_dim == 16
    with pytest.raises(ValueError, match="unknown model config"):
        detector_config("swin_xl")


def test_jit_grad_finite_with_drop_path(tiny):
    _, model, variables = tiny
    # 64x64: the stride-32 map (2x2) is smaller than the window (window shrink path)
    images = jax.random.uniform(jax.random.key(4), (2, 64, 64, 3), maxval=255.0)

    def loss(params, key):
        out = model.apply({"params": params}, images, train=True, rngs={"drop_path": key})
        return sum(jnp.mean(jnp.square(x)) for x in jax.tree_util.tree_leaves(out))

    value, grads = jax.jit(jax.value_and_grad(loss))(variables["params"], jax.random.key(5))
    assert np.isfinite(float(value))
    leaves = jax.tree_util.tree_leaves(grads)
    assert all(np.isfinite(np.asarray(g)).all() for g in leaves)
    assert count_params(grads) == count_params(variables["params"])
    # every parameter of the encoder receives a gradient signal
    enc = jax.tree_util.tree_leaves(grads["encoder"])
    assert sum(float(jnp.abs(g).sum()) > 0 for g in enc) == len(enc)
