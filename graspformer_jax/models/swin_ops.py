"""Elementwise pieces of the Swin block with hand-written gradients (``jax.custom_vjp``).

On a CPU the Swin train step is bound by memory traffic outside the matmuls: each extra pass
over a stage-1 activation (8 x 3136 tokens x 384 channels at batch 8) costs about as much as a
small dense layer. JAX's automatic gradients of these ops are correct but make extra passes:
the LayerNorm gradient of Flax's formula needs several reductions and saves more residuals,
and ``jax.nn.gelu``'s ``erfc`` form keeps its ``exp`` term from the forward pass as an extra
full-size residual. The versions here compute the same functions (to float32 rounding) with the
textbook gradients, saving only their input.
"""

from __future__ import annotations

import math
from functools import partial

import jax
import jax.numpy as jnp

_SQRT_HALF = 1.0 / math.sqrt(2.0)
_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)


# ---------------------------------------------------------------------------------- LayerNorm


def _ln_stats(x: jax.Array, eps: float):
    mean = jnp.mean(x, axis=-1, keepdims=True)
    centred = x - mean
    rstd = jax.lax.rsqrt(jnp.mean(centred * centred, axis=-1, keepdims=True) + eps)
    return mean, rstd


@partial(jax.custom_vjp, nondiff_argnums=(3,))
def layer_norm(x: jax.Array, scale: jax.Array, bias: jax.Array, eps: float) -> jax.Array:
    """LayerNorm over the last axis, two-pass variance (as PyTorch): ``(x - mean) * rstd *
    scale + bias``. x (..., C), scale and bias (C,)."""
    mean, rstd = _ln_stats(x, eps)
    return (x - mean) * rstd * scale + bias


def _layer_norm_fwd(x, scale, bias, eps):
    mean, rstd = _ln_stats(x, eps)
    return (x - mean) * rstd * scale + bias, (x, mean, rstd, scale)


def _layer_norm_bwd(eps, residuals, dy):
    x, mean, rstd, scale = residuals
    xhat = (x - mean) * rstd
    g = dy * scale
    dx = rstd * (g - jnp.mean(g, axis=-1, keepdims=True)
                 - xhat * jnp.mean(g * xhat, axis=-1, keepdims=True))
    rows = tuple(range(dy.ndim - 1))
    return dx, jnp.sum(dy * xhat, axis=rows), jnp.sum(dy, axis=rows)


layer_norm.defvjp(_layer_norm_fwd, _layer_norm_bwd)


# --------------------------------------------------------------------------------------- GELU


@jax.custom_vjp
def gelu(x: jax.Array) -> jax.Array:
    """Exact GELU as PyTorch computes it: ``0.5 * x * (1 + erf(x / sqrt(2)))``."""
    return 0.5 * x * (1.0 + jax.lax.erf(x * _SQRT_HALF))


def _gelu_fwd(x):
    return gelu(x), x


def _gelu_bwd(x, dy):
    # The barrier keeps XLA from merging this erf with the forward pass's (CSE), which would
    # store erf(x) as an extra full-size residual instead of recomputing it here.
    x = jax.lax.optimization_barrier(x)
    cdf = 0.5 * (1.0 + jax.lax.erf(x * _SQRT_HALF))
    pdf = jnp.exp(-0.5 * x * x) * _INV_SQRT_2PI
    return (dy * (cdf + x * pdf),)


gelu.defvjp(_gelu_fwd, _gelu_bwd)
