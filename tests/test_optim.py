"""Optimiser presets, schedules, the weight-decay mask and clipping."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from graspformer_jax.configs import OptimConfig, get_recipe
from graspformer_jax.training.optim import (
    SHORT_RUN_WARMUP_FRACTION,
    clip_by_global_norm,
    fitted_warmup,
    global_norm,
    learning_rate_table,
    make_optimizer,
    make_schedule,
    optimizer_at,
    warmup_note,
    weight_decay_mask,
)


def _tree():
    return {
        "encoder": {
            "layers_0": {
                "attn": {
                    "relative_position_bias_table": jnp.ones((49, 3)),
                    "qkv": {"kernel": jnp.ones((8, 24)), "bias": jnp.ones((24,))},
                },
                "norm1": {"scale": jnp.ones((8,)), "bias": jnp.ones((8,))},
            },
            "patch_embed": {"norm": {"scale": jnp.ones((8,))},
                            "proj": {"kernel": jnp.ones((4, 4, 3, 8))}},
        },
        "head_s8": {"tower_0": {"conv": {"kernel": jnp.ones((3, 3, 8, 4))},
                                "norm": {"scale": jnp.ones((4,)), "bias": jnp.ones((4,))}}},
    }


DECAYED = {
    "encoder/layers_0/attn/qkv/kernel",
    "encoder/patch_embed/proj/kernel",
    "head_s8/tower_0/conv/kernel",
}


def _flat(tree):
    return {"/".join(k.key for k in path): v
            for path, v in jax.tree_util.tree_flatten_with_path(tree)[0]}


def test_mask_on_hand_made_tree():
    mask = _flat(weight_decay_mask(_tree()))
    assert {k for k, v in mask.items() if v} == DECAYED


def test_paper_preset_values_and_step_schedule():
    PAPER = get_recipe("paper").optim
    assert (PAPER.name, PAPER.lr, PAPER.momentum, PAPER.schedule) == ("sgd", 1e-3, 0.99, "step")
    spe = 7
    lr = make_schedule(PAPER, steps_per_epoch=spe, total_steps=300)
    assert float(lr(0)) == pytest.approx(1e-3)
    assert float(lr(10 * spe - 1)) == pytest.approx(1e-3)
    assert float(lr(10 * spe)) == pytest.approx(1e-4)
    assert float(lr(20 * spe + 3)) == pytest.approx(1e-5)


def test_cosine_with_warmup():
    cfg = OptimConfig(name="adamw", lr=2e-3, weight_decay=0.05, schedule="cosine",
                      warmup_steps=10, clip_norm=1.0, final_lr_ratio=0.1)
    lr = make_schedule(cfg, steps_per_epoch=5, total_steps=110)
    assert float(lr(0)) == pytest.approx(0.0)
    assert float(lr(5)) == pytest.approx(1e-3)
    assert float(lr(10)) == pytest.approx(2e-3)
    assert float(lr(60)) == pytest.approx(2e-4 + 0.5 * (2e-3 - 2e-4), rel=1e-5)  # cosine midpoint
    assert float(lr(110)) == pytest.approx(2e-4, rel=1e-5)


def test_step_schedule_with_warmup_keeps_epoch_boundaries():
    cfg = OptimConfig(lr=1.0, schedule="step", warmup_steps=4, decay_every_epochs=2)
    lr = make_schedule(cfg, steps_per_epoch=5, total_steps=100)
    assert [float(lr(s)) for s in (0, 2, 4, 9, 10, 20)] == pytest.approx(
        [0.0, 0.5, 1.0, 1.0, 0.1, 0.01])


@pytest.mark.parametrize("cfg", [
    OptimConfig(name="adamw", lr=2e-3, schedule="cosine", warmup_steps=3, final_lr_ratio=0.1,
                weight_decay=0.05, clip_norm=1.0),
    OptimConfig(name="sgd", lr=0.1, momentum=0.9, schedule="step", decay_every_epochs=1.0,
                warmup_steps=2, weight_decay=1e-4),
    OptimConfig(name="sgd", lr=0.01, momentum=0.9, schedule="constant"),
], ids=["adamw-cosine", "sgd-step", "sgd-constant"])
def test_learning_rate_as_input_follows_the_schedule_with_the_same_state(cfg):
    """The loop's path: entry ``step`` of the table fed to ``optimizer_at`` gives, update for
    update, the parameters and optimiser state of the schedule inside ``make_optimizer``."""
    steps_per_epoch, total = 3, 9
    table = learning_rate_table(cfg, steps_per_epoch=steps_per_epoch, total_steps=total)
    schedule = make_schedule(cfg, steps_per_epoch=steps_per_epoch, total_steps=total)
    assert table.dtype == np.float32 and table.shape == (total,)
    np.testing.assert_allclose(table, [float(schedule(jnp.int32(i))) for i in range(total)],
                               rtol=1e-6, atol=1e-12)
    assert table.max() == pytest.approx(cfg.lr, rel=1e-6)
    assert table[0] == (0.0 if cfg.warmup_steps else cfg.lr)  # the warm-up starts at 0
    baked = make_optimizer(cfg, steps_per_epoch=steps_per_epoch, total_steps=total)
    fed = optimizer_at(cfg)
    params = {"w": jnp.asarray([[1.0, -2.0], [0.5, 3.0]]), "b": jnp.asarray([0.1, -0.1])}
    a, sa = params, baked.init(params)
    b, sb = params, fed(0.0).init(params)
    assert jax.tree.structure(sa) == jax.tree.structure(sb)  # checkpoints keep their layout
    rng = np.random.default_rng(0)
    for step in range(total):
        g = jax.tree.map(lambda x: jnp.asarray(rng.normal(size=x.shape), jnp.float32), params)
        ua, sa = baked.update(g, sa, a)
        ub, sb = jax.jit(lambda g, s, p, lr: fed(lr).update(g, s, p))(g, sb, b, table[step])
        a, b = optax.apply_updates(a, ua), optax.apply_updates(b, ub)
        for x, y in zip(jax.tree.leaves((a, sa)), jax.tree.leaves((b, sb)), strict=True):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-7)
    assert not np.allclose(np.asarray(a["w"]), np.asarray(params["w"]))  # it did train


def test_sgd_momentum_matches_manual_trace():
    cfg = OptimConfig(name="sgd", lr=0.1, momentum=0.99, schedule="constant")
    params = {"w": jnp.asarray([1.0, -2.0])}
    tx = make_optimizer(cfg, steps_per_epoch=1, total_steps=10)
    state = tx.init(params)
    g = {"w": jnp.asarray([0.5, 1.0])}
    u1, state = tx.update(g, state, params)
    u2, state = tx.update(g, state, params)
    np.testing.assert_allclose(u1["w"], -0.1 * np.array([0.5, 1.0]), rtol=1e-6)
    np.testing.assert_allclose(u2["w"], -0.1 * 1.99 * np.array([0.5, 1.0]), rtol=1e-6)


@pytest.mark.parametrize("name", ["sgd", "adamw"])
def test_weight_decay_only_touches_masked_leaves(name):
    cfg = OptimConfig(name=name, lr=0.1, momentum=0.9, weight_decay=0.5, schedule="constant")
    params = _tree()
    tx = make_optimizer(cfg, steps_per_epoch=1, total_steps=10)
    zero = jax.tree_util.tree_map(jnp.zeros_like, params)
    updates, _ = tx.update(zero, tx.init(params), params)
    for key, u in _flat(updates).items():
        if key in DECAYED:  # both: -lr * wd * param = -0.05 (Adam's moment terms are 0)
            np.testing.assert_allclose(u, -0.05, rtol=1e-5, err_msg=key)
        else:
            np.testing.assert_array_equal(u, 0.0, err_msg=key)


def test_clip_norm_bounds_the_update():
    cfg = OptimConfig(name="sgd", lr=1.0, momentum=0.0, schedule="constant", clip_norm=1.0)
    params = {"a": jnp.zeros(3), "b": jnp.zeros((2, 2))}
    tx = make_optimizer(cfg, steps_per_epoch=1, total_steps=1)
    grads = {"a": jnp.full(3, 100.0), "b": jnp.full((2, 2), -50.0)}
    updates, _ = tx.update(grads, tx.init(params), params)
    assert float(optax.tree.norm(updates)) == pytest.approx(1.0, rel=1e-5)
    no_clip = make_optimizer(dataclasses.replace(cfg, clip_norm=None), steps_per_epoch=1,
                             total_steps=1)
    updates, _ = no_clip.update(grads, no_clip.init(params), params)
    assert float(optax.tree.norm(updates)) == pytest.approx(float(optax.tree.norm(grads)))


def test_fused_global_norm_and_clip_match_float64_and_optax():
    """The one-reduction norm equals the float64 norm of all leaves (and optax's per-leaf one);
    the clip built on it gives optax's clipped updates, below and above the limit, with the
    same (empty) state, so checkpoints keep their layout."""
    rng = np.random.default_rng(0)
    tree = {"w": rng.normal(size=(7, 5)).astype(np.float32), "b": rng.normal(size=3).astype(
        np.float32), "deep": {"k": rng.normal(size=(2, 3, 4)).astype(np.float32)}}
    want = np.sqrt(sum(np.sum(np.asarray(x, np.float64) ** 2) for x in jax.tree.leaves(tree)))
    for fused in (True, False):
        assert float(jax.jit(lambda t, f=fused: global_norm(t, fused=f))(tree)) == \
            pytest.approx(want, rel=1e-6)
    for limit in (0.5 * want, 2.0 * want):
        ours, theirs = clip_by_global_norm(limit), optax.clip_by_global_norm(limit)
        got, state = ours.update(tree, ours.init(tree))
        ref, ref_state = theirs.update(tree, theirs.init(tree))
        assert type(state) is type(ref_state)
        for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(ref), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-6)
        assert float(global_norm(got)) == pytest.approx(min(limit, want), rel=1e-6)


def test_bad_configs_raise():
    with pytest.raises(ValueError, match="name"):
        OptimConfig(name="lion")
    with pytest.raises(ValueError, match="schedule"):
        OptimConfig(schedule="poly")
    with pytest.raises(ValueError, match="clip_norm"):
        OptimConfig(clip_norm=0.0)


def test_a_warmup_longer_than_the_run_is_cut_to_a_quarter_of_it():
    """The default recipe (warm-up 30) tried for 24 steps: the cosine warms up for 6 steps,
    peaks, then decays to its end value at step 24, and the run is told so."""
    cfg = get_recipe("default").optim
    assert (cfg.schedule, cfg.warmup_steps, SHORT_RUN_WARMUP_FRACTION) == ("cosine", 30, 0.25)
    assert fitted_warmup(cfg, 24) == 6
    lr = make_schedule(cfg, steps_per_epoch=36, total_steps=24)
    assert float(lr(0)) == 0.0
    assert float(lr(3)) == pytest.approx(cfg.lr / 2)
    assert float(lr(6)) == pytest.approx(cfg.lr)
    assert float(lr(24)) == pytest.approx(cfg.lr * cfg.final_lr_ratio, abs=1e-12)
    assert warmup_note(cfg, 24) == (
        "warm-up: optim.warmup_steps=30 does not fit a run of 24 steps; warming up for 6 "
        "steps (25% of the run) instead")
    # A warm-up that fits is the user's choice: untouched, no note; a one-step run: none.
    assert fitted_warmup(cfg, 31) == 30 and warmup_note(cfg, 31) is None
    assert fitted_warmup(cfg, 1) == 0
    step = dataclasses.replace(cfg, schedule="step", warmup_steps=10)
    assert float(make_schedule(step, steps_per_epoch=5, total_steps=8)(2)) == pytest.approx(
        cfg.lr)  # warm-up cut to 2 steps
