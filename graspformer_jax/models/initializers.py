"""Parameter initialisers that compile fast on CPU.

``jax.random.normal`` with the default threefry PRNG costs seconds of XLA compile time per
parameter on this CPU (measured: 123 normals -> ~20 s of compile on 2 busy cores), which made
``model.init`` slower than a training step. These initialisers turn the given key into an
``rbg`` key (XLA's RngBitGenerator) and draw normals by Box-Muller (~7x faster to compile).
The result is still a deterministic function of the key passed to ``model.init``.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp


def _standard_normal(key: jax.Array, shape, dtype) -> jax.Array:
    """i.i.d. N(0, 1) of ``shape`` from ``key`` (any PRNG impl): RngBitGenerator + Box-Muller."""
    data = jax.random.key_data(key).reshape(-1).astype(jnp.uint32)
    rbg = jax.random.wrap_key_data(jnp.resize(data, (4,)), impl="rbg")
    n = max(1, math.prod(shape))
    bits = jax.random.bits(rbg, (2, n), jnp.uint32)
    u = (bits >> 8).astype(jnp.float32) * (1.0 / (1 << 24))  # [0, 1) with 24-bit resolution
    z = jnp.sqrt(-2.0 * jnp.log1p(-u[0])) * jnp.cos(2.0 * math.pi * u[1])
    return z[: math.prod(shape)].reshape(shape).astype(dtype)


def normal(std: float):
    """N(0, std**2) initialiser (Flax signature ``init(key, shape, dtype)``)."""

    def init(key, shape, dtype=jnp.float32):
        return std * _standard_normal(key, shape, dtype)

    return init


def he_normal():
    """N(0, 2 / fan_in) for conv / dense kernels whose last axis is the output (Flax layout)."""

    def init(key, shape, dtype=jnp.float32):
        fan_in = max(1, math.prod(shape[:-1]))
        return math.sqrt(2.0 / fan_in) * _standard_normal(key, shape, dtype)

    return init


def lecun_normal():
    """N(0, 1 / fan_in) (Flax layout, last axis = outputs)."""

    def init(key, shape, dtype=jnp.float32):
        fan_in = max(1, math.prod(shape[:-1]))
        return math.sqrt(1.0 / fan_in) * _standard_normal(key, shape, dtype)

    return init
