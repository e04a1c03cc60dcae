"""EMA of the parameters: the recurrence against a float64 hand computation, picked out of the
optimiser state, reached from --set, and restored from a checkpoint for inference."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from graspformer_jax import configs as C
from graspformer_jax.training import checkpoints as ck
from graspformer_jax.training.ema import EmaState, ema_params, find_ema, with_ema
from graspformer_jax.training.optim import make_optimizer
from graspformer_jax.training.state import TrainState


def test_recurrence_matches_float64():
    decay, lr = 0.9, 0.1
    tx = with_ema(optax.sgd(lr), decay)
    params = {"w": jnp.array([1.0, -2.0], jnp.float32)}
    state = tx.init(params)
    p64, ema64 = np.array([1.0, -2.0]), np.array([1.0, -2.0])
    for t in range(1, 31):
        grads = jax.tree.map(lambda w: 2.0 * w, params)  # d/dw of w^2
        updates, state = tx.update(grads, state, params)
        params = optax.apply_updates(params, updates)
        p64 = p64 - lr * 2.0 * p64
        d = min(decay, (1 + t) / (10 + t))
        ema64 = d * ema64 + (1 - d) * p64
        np.testing.assert_allclose(np.asarray(params["w"]), p64, rtol=1e-5)
        np.testing.assert_allclose(np.asarray(state[1].ema["w"]), ema64, rtol=1e-5, atol=1e-7)
    assert int(state[1].count) == 30
    assert not np.allclose(ema64, p64)  # the average lags the parameters
    with pytest.raises(ValueError, match="needs the parameters"):
        tx.update(grads, state)
    with pytest.raises(ValueError, match=r"in \(0, 1\)"):
        with_ema(optax.sgd(lr), 1.0)


def test_config_reaches_the_optimiser_and_params_are_picked():
    cfg = C.build_config("default", ["optim.ema_decay=0.99"])
    params = {"dense": {"kernel": jnp.ones((2, 2)), "bias": jnp.zeros(2)}}
    opt_state = make_optimizer(cfg.optim, steps_per_epoch=2, total_steps=100).init(params)
    found = find_ema(opt_state)
    assert isinstance(found, EmaState)
    state = TrainState(step=jnp.zeros((), jnp.int32), params=params,
                       opt_state=(opt_state[0], found._replace(ema=jax.tree.map(
                           lambda x: x + 5.0, params))))
    assert float(ema_params(state)["dense"]["bias"][0]) == 5.0
    plain = C.build_config("default", [])
    no_ema = make_optimizer(plain.optim, steps_per_epoch=2, total_steps=100).init(params)
    assert find_ema(no_ema) is None
    assert ema_params(TrainState(state.step, params, no_ema)) is params
    with pytest.raises(C.ConfigError, match="ema_decay"):
        C.build_config("default", ["optim.ema_decay=1.5"])


def test_load_for_inference_gives_the_ema(tmp_path):
    cfg = C.build_config("default", ["model=swin_test", "data.image_size=64",
                                     "optim.ema_decay=0.9", "loop.steps=100"])
    shapes = ck.abstract_params(cfg.model, 64)
    rng = np.random.default_rng(0)
    params = jax.tree.map(lambda s: rng.normal(size=s.shape).astype(s.dtype), shapes)
    tx = make_optimizer(cfg.optim, steps_per_epoch=2, total_steps=100)
    inner, ema = tx.init(params)
    ema = ema._replace(ema=jax.tree.map(lambda p: p * 0.5, params))
    state = TrainState(step=np.array(3, np.int32), params=params, opt_state=(inner, ema))
    ckpt = ck.Checkpointer(tmp_path / "checkpoints", async_save=False)
    ckpt.save(3, state, iterator_state={}, meta={"config": C.to_dict(cfg)})
    ckpt.close()
    _, got = ck.load_for_inference(tmp_path)
    _, raw = ck.load_for_inference(tmp_path, ema=False)
    for g, r, p in zip(jax.tree.leaves(got), jax.tree.leaves(raw), jax.tree.leaves(params),
                       strict=True):
        np.testing.assert_array_equal(np.asarray(g), np.asarray(p) * 0.5)
        np.testing.assert_array_equal(np.asarray(r), np.asarray(p))
