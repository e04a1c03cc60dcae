"""The train step (jitted as the loop jits it): loss goes down, runs are deterministic, padding
rows do not count, and the eval step returns the head contract's shapes. The model is swin_test
with one block a stage (the shifted-window blocks are tested in test_swin.py and trained by
every tiny run): what is tested here is the step, and none of the three train steps compiled
here is shared with another test, so each costs its whole compile (at O0: 31.5 CPU s to trace
and compile against 36.5 with two blocks a stage; this module 95 against 115 CPU s)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from graspformer_jax.configs import ObjectiveConfig, OptimConfig, detector_config, swin_config
from graspformer_jax.models.detector import GraspDetector
from graspformer_jax.training import programs, sharding
from graspformer_jax.training.optim import optimizer_at, weight_decay_mask
from graspformer_jax.training.state import TrainState, create_train_state
from graspformer_jax.training.step import (
    make_eval_loss_step,
    make_eval_step,
    make_train_step,
    step_inputs,
)

S = 64
# swin_test, one block a stage: the step's tests need a real detector, not two blocks a stage.
MODEL = detector_config("swin_test", encoder=swin_config("swin_test", depths=(1, 1, 1, 1)))


def _batch(seed=0, b=2, g=4):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(12, S - 12, (b, g, 2))
    wh = rng.uniform(10, 30, (b, g, 2))
    th = rng.uniform(-1.5, 1.5, (b, g, 1))
    return {
        "image": rng.integers(0, 256, (b, S, S, 3), dtype=np.uint8),
        "grasps": np.concatenate([xy, wh, th], -1).astype(np.float32),
        "count": np.full((b,), g, np.int32),
        "classes": np.zeros((b, g), np.int32),
        "instances": np.zeros((b, g), np.int32),
        "valid": np.ones((b,), bool),
        "index": np.arange(b, dtype=np.int64),
    }


@pytest.fixture(scope="module")
def setup():
    model = GraspDetector(MODEL)
    cfg = OptimConfig(name="adamw", lr=3e-3, weight_decay=0.01, schedule="constant",
                      clip_norm=5.0)
    optimizer = optimizer_at(cfg)
    tx = optimizer(cfg.lr)
    objective = ObjectiveConfig(level_assignment="all")
    mesh = sharding.make_mesh()
    # The loop's init program, so the state is in the mesh layout: one that is not would be
    # traced (and compiled) once more at the second step, whose input is the first's output.
    init = programs.init_state(("test_step",), lambda rng: create_train_state(model, tx, rng, S),
                               jax.random.PRNGKey(0), mesh)
    state0 = init.jitted(jax.random.PRNGKey(0))
    step = make_train_step(model, optimizer, objective)
    return model, tx, objective, jitted(step, mesh, init.shardings, cfg.lr), state0


def jitted(step, mesh, shardings, lr):
    """The loop's path: the plain step jitted once on a (1-device) mesh with the state's
    ``shardings``, at the constant learning rate ``lr``."""
    run = sharding.shard_train_step(step, mesh, shardings)
    return lambda st, batch, key: run(st, step_inputs(batch), key, np.float32(lr))


def _copy(state):
    return jax.tree_util.tree_map(jnp.array, state)


def _run(step, state, batch, n):
    losses = []
    for i in range(n):
        state, metrics = step(state, batch, jax.random.fold_in(jax.random.PRNGKey(1), i))
        losses.append(float(metrics["loss"]))
    return state, losses, metrics


def test_loss_decreases_on_a_tiny_batch(setup):
    _, _, _, step, state0 = setup
    state, losses, metrics = _run(step, _copy(state0), _batch(), 25)
    assert int(state.step) == 25
    assert np.all(np.isfinite(losses))
    assert np.mean(losses[-3:]) < 0.85 * np.mean(losses[:3]), losses
    assert np.all(np.diff(losses[:10]) < 0), losses  # steady descent at the start
    assert set(metrics) == {"loss", "box", "angle", "class", "conf", "size", "grad_norm",
                            "n_pos"}
    assert float(metrics["n_pos"]) > 0 and float(metrics["grad_norm"]) > 0


def test_step_is_deterministic(setup):
    _, _, _, step, state0 = setup
    batch = _batch(1)
    a, la, _ = _run(step, _copy(state0), batch, 3)
    b, lb, _ = _run(step, _copy(state0), batch, 3)
    assert la == lb
    for x, y in zip(jax.tree_util.tree_leaves(a.params), jax.tree_util.tree_leaves(b.params),
                    strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_invalid_rows_do_not_count(setup):
    model, _, objective, _, state0 = setup
    eval_loss = make_eval_loss_step(model, objective)
    batch = _batch(2)
    one = {k: v[:1] for k, v in batch.items()}
    padded = dict(batch)
    padded["valid"] = np.array([True, False])
    t_one = eval_loss(state0.params, {**one, "valid": np.array([True])})
    t_pad = eval_loss(state0.params, padded)
    for key in ("box", "angle", "conf", "n_pos"):
        assert float(t_pad[key]) == pytest.approx(float(t_one[key]), rel=1e-5), key


def test_eval_step_shapes(setup):
    model, _, _, _, state0 = setup
    out = make_eval_step(model)(state0.params, _batch()["image"])
    for name, stride in (("s8", 8), ("s16", 16), ("s32", 32)):
        n = S // stride
        assert out[name].confidence.shape == (2, n, n)
        assert out[name].box.shape == (2, n, n, 4)
        assert out[name].angle.shape == (2, n, n, 18)
        assert out[name].category.shape == (2, n, n, 1)


def test_state_is_a_pytree_with_int32_step(setup):
    _, _, _, _, state0 = setup
    assert isinstance(state0, TrainState) and state0.step.dtype == jnp.int32
    leaves = jax.tree_util.tree_leaves(state0)
    assert len(leaves) > 3


def test_mask_on_the_real_model_tree(setup):
    _, _, _, _, state0 = setup
    flat = {"/".join(str(k.key) for k in path): (leaf.ndim, decay) for (path, leaf), decay in zip(
        jax.tree_util.tree_flatten_with_path(state0.params)[0],
        jax.tree_util.tree_leaves(weight_decay_mask(state0.params)), strict=True)}
    tables = [k for k in flat if "relative_position_bias_table" in k]
    norms = [k for k in flat if "norm" in k.lower()]
    assert tables and norms
    assert not any(flat[k][1] for k in tables + norms)
    assert not any(decay for nd, decay in flat.values() if nd < 2)  # biases, scales
    kernels = [k for k in flat if k.endswith("kernel") and "norm" not in k.lower()]
    assert kernels and all(flat[k][1] for k in kernels)


def test_iou_any_confidence_target_trains_in_the_jitted_step(setup):
    """conf_target="iou_any" through the real path (targets assigned inside the step, every
    image's grasps reaching the loss): finite losses and a confidence term that differs from
    the assigned-grasp "iou" target's on the same batch and parameters. (The total need not
    fall in 8 steps: as boxes improve, a soft target's BCE floor, its entropy, rises.)"""
    import dataclasses

    model, tx, objective, _, state0 = setup
    mesh = sharding.make_mesh()
    init = programs.init_state(("test_step",), lambda rng: create_train_state(model, tx, rng, S),
                               jax.random.PRNGKey(0), mesh)
    optimizer = optimizer_at(OptimConfig(name="adamw", lr=3e-3, weight_decay=0.01,
                                         schedule="constant", clip_norm=5.0))
    conf = {}
    for target in ("iou", "iou_any"):
        cfg = dataclasses.replace(objective, conf_target=target)
        step = jitted(make_train_step(model, optimizer, cfg), mesh, init.shardings, 3e-3)
        _, losses, metrics = _run(step, _copy(state0), _batch(2), 8)
        assert np.all(np.isfinite(losses)), (target, losses)
        conf[target] = float(metrics["conf"])
    assert conf["iou"] != conf["iou_any"]
