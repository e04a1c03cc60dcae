"""Hand-written gradients of the Swin block's elementwise ops (``models/swin_ops.py``) against
float64 NumPy references and against JAX's automatic gradients of the textbook formulas."""

import math

import jax
import jax.numpy as jnp
import numpy as np
from jax.test_util import check_grads

from graspformer_jax.models.swin_ops import gelu, layer_norm


def _np_layer_norm(x, scale, bias, eps):
    x = x.astype(np.float64)
    mean = x.mean(-1, keepdims=True)
    var = ((x - mean) ** 2).mean(-1, keepdims=True)
    return (x - mean) / np.sqrt(var + eps) * scale + bias


def test_layer_norm_matches_float64_and_autodiff():
    rng = np.random.default_rng(0)
    # a large common offset: the two-pass variance keeps full precision where E[x^2] - E[x]^2
    # would cancel
    x = (rng.normal(size=(4, 5, 24)) * 3.0 + 40.0).astype(np.float32)
    scale = rng.normal(1.0, 0.3, 24).astype(np.float32)
    bias = rng.normal(0.0, 0.3, 24).astype(np.float32)
    got = np.asarray(layer_norm(x, scale, bias, 1e-5))
    np.testing.assert_allclose(got, _np_layer_norm(x, scale, bias, 1e-5), rtol=0, atol=2e-5)

    def reference(x, s, b):  # the textbook formula, differentiated by JAX
        mean = jnp.mean(x, -1, keepdims=True)
        var = jnp.mean((x - mean) ** 2, -1, keepdims=True)
        return (x - mean) / jnp.sqrt(var + 1e-5) * s + b

    weights = jnp.asarray(rng.normal(size=x.shape), jnp.float32)
    ours = jax.grad(lambda *a: jnp.sum(layer_norm(*a, 1e-5) * weights), (0, 1, 2))(x, scale, bias)
    want = jax.grad(lambda *a: jnp.sum(reference(*a) * weights), (0, 1, 2))(x, scale, bias)
    for g, w in zip(ours, want, strict=True):
        np.testing.assert_allclose(np.asarray(g), np.asarray(w), rtol=1e-4,
                                   atol=1e-4 * float(np.abs(w).max()))


def test_layer_norm_gradient_numerically():
    rng = np.random.default_rng(1)
    x = jnp.asarray(rng.normal(size=(3, 8)))
    scale, bias = jnp.asarray(rng.normal(size=8)), jnp.asarray(rng.normal(size=8))
    check_grads(lambda x, s, b: layer_norm(x, s, b, 1e-5), (x, scale, bias), order=1,
                modes=("rev",), atol=2e-2, rtol=2e-2)


def test_gelu_is_pytorchs_exact_gelu_with_its_derivative():
    x = np.linspace(-9.0, 9.0, 721).astype(np.float32)
    erf = np.vectorize(math.erf)
    x64 = x.astype(np.float64)
    want = 0.5 * x64 * (1.0 + erf(x64 / math.sqrt(2.0)))
    want_grad = 0.5 * (1.0 + erf(x64 / math.sqrt(2.0))) + x64 * np.exp(-x64**2 / 2) / math.sqrt(
        2.0 * math.pi)
    np.testing.assert_allclose(np.asarray(gelu(x)), want, rtol=1e-6, atol=1e-6)
    grad = np.asarray(jax.vmap(jax.grad(gelu))(x))
    np.testing.assert_allclose(grad, want_grad, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(gelu(x)),
                               np.asarray(jax.nn.gelu(x, approximate=False)), atol=1e-6)
