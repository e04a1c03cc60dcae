"""Rematerialised Swin blocks (``SwinConfig.remat``): same parameters, outputs and gradients.

Remat only changes what the backward pass stores, so the parameter tree must be the same
(checkpoints and imported weights stay interchangeable) and the loss and gradients must agree
to float32 rounding (recomputation fuses differently: 1e-5 relative, plus 1e-5 of the largest
gradient of each parameter array absolute; measured 2.4e-7 of it), with stochastic depth on (the
same drop-path draws in both).
"""

from __future__ import annotations

import dataclasses
import re

import jax
import jax.numpy as jnp
import numpy as np

from graspformer_jax.configs import swin_config
from graspformer_jax.models.swin import SwinEncoder


def test_remat_blocks_keep_parameters_outputs_and_gradients():
    # Two stages (a plain and a shifted block each) keep the two gradient compiles short.
    plain = swin_config("swin_test", depths=(2, 2), num_heads=(1, 2), out_indices=(0, 1),
                        drop_path_rate=0.3)
    remat = dataclasses.replace(plain, remat=True)
    images = jax.random.normal(jax.random.PRNGKey(0), (2, 64, 64, 3))
    params = jax.jit(SwinEncoder(plain).init)(jax.random.PRNGKey(1), images)["params"]
    remat_params = jax.eval_shape(SwinEncoder(remat).init, jax.random.PRNGKey(1), images)
    assert jax.tree.structure(remat_params["params"]) == jax.tree.structure(params)

    def objective(config):
        def fn(p):
            out = SwinEncoder(config).apply({"params": p}, images, train=True,
                                            rngs={"drop_path": jax.random.PRNGKey(2)})
            return sum(jnp.sum(jnp.sin(o)) for o in out.values())

        return fn

    def loss(config):
        return jax.jit(jax.value_and_grad(objective(config)))(params)

    # The remat version really checkpoints (one checkpoint region per block), the plain one not.
    def checkpoints(config):  # jax prints the checkpoint primitive as "remat2"
        text = str(jax.make_jaxpr(objective(config))(params))
        return len(re.findall(r"\b(?:remat2|checkpoint)\[", text))

    assert checkpoints(remat) == 4 and checkpoints(plain) == 0

    value, grads = loss(plain)
    remat_value, remat_grads = loss(remat)
    np.testing.assert_allclose(remat_value, value, rtol=1e-5)
    flat, remat_flat = jax.tree.leaves(grads), jax.tree.leaves(remat_grads)
    assert max(float(jnp.max(jnp.abs(g))) for g in flat) > 1e-3  # gradients are not all zero
    for g, r in zip(flat, remat_flat, strict=True):
        scale = float(jnp.max(jnp.abs(g)))
        np.testing.assert_allclose(r, g, rtol=1e-5, atol=1e-5 * scale)
