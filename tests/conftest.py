"""Shared test helpers."""

import jax
import numpy as np
import pytest

from graspformer_jax.training.checkpoints import abstract_params


@pytest.fixture(scope="session")
def random_params():
    """``random_params(model_cfg, size, seed=0)``: parameters of the right shapes for ``size``²
    inputs without running ``model.init`` (norm scales near 1, everything else near 0)."""

    def make(model_cfg, size, seed=0):
        rng = np.random.default_rng(seed)

        def leaf(path, a):
            base = 1.0 if "scale" in jax.tree_util.keystr(path) else 0.0
            return (base + 0.05 * rng.standard_normal(a.shape)).astype(a.dtype)

        return jax.tree_util.tree_map_with_path(leaf, abstract_params(model_cfg, size))

    return make
