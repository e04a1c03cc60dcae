"""bfloat16 compute with float32 parameters (graspformer_jax/training/precision.py).

Tolerance of the loss agreement: bf16 keeps 8 significant bits (relative rounding 2^-9 = 0.2 %
per operation); through the swin_test detector (parameters perturbed so that every head is
active) and the float32 loss the errors partly average out. Measured on this CPU on three
random batches: 0.10-0.11 % relative on the total loss, <= 0.15 % on each term. The test allows
1 % (about 9x the measured error).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from graspformer_jax.training.precision import (
    MixedPrecisionModel,
    cast_floating,
    mixed_precision_apply,
    resolve_dtype,
    training_model,
)

LOSS_RTOL = 1e-2
S = 64


def test_cast_floating_casts_only_floats():
    tree = {"w": jnp.ones((2,), jnp.float32), "n": jnp.arange(3), "b": jnp.array([True])}
    out = cast_floating(tree, "bfloat16")
    assert out["w"].dtype == jnp.bfloat16
    assert out["n"].dtype == tree["n"].dtype and out["b"].dtype == jnp.bool_


def test_resolve_dtype_rejects_unknown_names():
    assert resolve_dtype("bfloat16") == jnp.bfloat16
    with pytest.raises(ValueError, match="unknown compute dtype"):
        resolve_dtype("float8")


def test_mixed_precision_apply_computes_in_bf16_and_returns_float32_grads():
    seen = {}

    def apply(variables, x):
        seen["dtype"] = (variables["w"].dtype, x.dtype)
        return {"y": x @ variables["w"]}

    wrapped = mixed_precision_apply(apply, "bfloat16")
    w = {"w": jnp.full((3, 2), 0.5, jnp.float32)}
    x = jnp.arange(6, dtype=jnp.float32).reshape(2, 3)
    out = wrapped(w, x)
    assert seen["dtype"] == (jnp.bfloat16, jnp.bfloat16)
    assert out["y"].dtype == jnp.float32
    np.testing.assert_allclose(out["y"], x @ w["w"], rtol=1e-2)
    grads = jax.grad(lambda p: wrapped(p, x)["y"].sum())(w)
    assert grads["w"].dtype == jnp.float32  # the gradient of the cast brings float32 back
    np.testing.assert_allclose(grads["w"], np.repeat(x.sum(0)[:, None], 2, 1), rtol=1e-2)
    assert mixed_precision_apply(apply, "float32") is apply


def _batch(seed=0, b=4, g=4):
    rng = np.random.default_rng(seed)
    grasps = np.concatenate([rng.uniform(12, S - 12, (b, g, 2)), rng.uniform(10, 30, (b, g, 2)),
                             rng.uniform(-1.5, 1.5, (b, g, 1))], -1).astype(np.float32)
    return {"image": rng.integers(0, 256, (b, S, S, 3), dtype=np.uint8), "grasps": grasps,
            "count": np.full((b,), g, np.int32), "classes": np.zeros((b, g), np.int32),
            "valid": np.ones((b,), bool)}


def test_bf16_detector_loss_matches_float32_and_trains_float32_params(random_params):
    from graspformer_jax.configs import ObjectiveConfig, OptimConfig, detector_config
    from graspformer_jax.models.detector import GraspDetector
    from graspformer_jax.training.optim import optimizer_at
    from graspformer_jax.training.state import TrainState
    from graspformer_jax.training.step import make_loss_fn, make_train_step

    model = GraspDetector(detector_config("swin_test"))
    bf16_model = MixedPrecisionModel(model, "bfloat16")
    objective = ObjectiveConfig(level_assignment="all")
    optimizer = optimizer_at(OptimConfig(name="sgd", lr=0.01, momentum=0.9, schedule="constant"))
    # Random parameters (every head active: at init the box branch outputs exactly 0 in any
    # dtype, which would leave its comparison empty), made in NumPy: no init program to compile.
    params = jax.tree.map(jnp.asarray, random_params(detector_config("swin_test"), S, seed=7))
    batch = _batch()
    rng = jax.random.PRNGKey(1)

    def loss_of(m):
        loss_fn = make_loss_fn(m, objective)
        return jax.jit(lambda p, b: loss_fn(p, b, rng, False))(params, batch)

    loss32, terms32 = loss_of(model)
    loss16, terms16 = loss_of(bf16_model)
    assert loss16.dtype == jnp.float32 and np.isfinite(float(loss16))
    np.testing.assert_allclose(float(loss16), float(loss32), rtol=LOSS_RTOL)
    for name in ("box", "angle", "conf"):
        np.testing.assert_allclose(float(terms16[name]), float(terms32[name]), rtol=LOSS_RTOL,
                                   atol=1e-4, err_msg=name)

    # model.dtype="bfloat16" is what turns the policy on in the train step
    bf16_cfg = GraspDetector(detector_config("swin_test", dtype="bfloat16"))
    assert isinstance(training_model(bf16_cfg), MixedPrecisionModel)
    assert training_model(model) is model
    # Traced, not compiled: the step's output dtypes. That the bf16 step runs and trains close
    # to float32 is test_loop's bf16 run (through the config and the loop).
    state = TrainState(step=jnp.zeros((), jnp.int32), params=params,
                       opt_state=optimizer(0.01).init(params))
    new_state, metrics = jax.eval_shape(make_train_step(bf16_cfg, optimizer, objective), state,
                                        batch, rng, np.float32(0.01))
    dtypes = {leaf.dtype for leaf in jax.tree.leaves((new_state.params, new_state.opt_state))
              if jnp.issubdtype(leaf.dtype, jnp.floating)}
    assert dtypes == {jnp.dtype(jnp.float32)}  # master weights and optimiser state stay float32
    assert metrics["loss"].dtype == jnp.float32 and metrics["grad_norm"].shape == ()
