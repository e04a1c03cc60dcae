"""Optimisers (optax) and learning-rate schedules of the training recipes."""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax

from graspformer_jax.configs.optim import NO_DECAY_PATTERNS, OptimConfig
from graspformer_jax.training.ema import with_ema

#: A warm-up that does not fit the run (``warmup_steps >= total_steps``, e.g. a 24-step try of
#: a recipe that warms up for 100) is cut to this fraction of the run.
SHORT_RUN_WARMUP_FRACTION = 0.25


def fitted_warmup(cfg: OptimConfig, total_steps: int) -> int:
    """The warm-up steps the schedule uses: ``cfg.warmup_steps``, or, when that is not below
    ``total_steps``, ``SHORT_RUN_WARMUP_FRACTION`` of the run (rounded down)."""
    if cfg.warmup_steps < total_steps:
        return cfg.warmup_steps
    return int(total_steps * SHORT_RUN_WARMUP_FRACTION)


def warmup_note(cfg: OptimConfig, total_steps: int) -> str | None:
    """The line a run prints when :func:`fitted_warmup` cut its warm-up, else None."""
    warm = fitted_warmup(cfg, total_steps)
    if warm == cfg.warmup_steps:
        return None
    return (f"warm-up: optim.warmup_steps={cfg.warmup_steps} does not fit a run of "
            f"{total_steps} steps; warming up for {warm} steps "
            f"({SHORT_RUN_WARMUP_FRACTION:.0%} of the run) instead")


def make_schedule(cfg: OptimConfig, *, steps_per_epoch: int, total_steps: int) -> optax.Schedule:
    """Learning rate as a function of the optimiser step count (the warm-up of
    :func:`fitted_warmup`)."""
    if steps_per_epoch <= 0 or total_steps <= 0:
        raise ValueError(
            f"make_schedule: steps_per_epoch ({steps_per_epoch}) and total_steps ({total_steps}) "
            "must be > 0"
        )
    warm = fitted_warmup(cfg, total_steps)
    if cfg.schedule == "cosine":
        return optax.warmup_cosine_decay_schedule(
            init_value=0.0,
            peak_value=cfg.lr,
            warmup_steps=warm,
            decay_steps=total_steps,
            end_value=cfg.lr * cfg.final_lr_ratio,
        )
    if cfg.schedule == "step":
        every = max(1, round(cfg.decay_every_epochs * steps_per_epoch))
        main = optax.exponential_decay(
            cfg.lr, transition_steps=every, decay_rate=cfg.decay_factor, staircase=True
        )
    else:
        main = optax.constant_schedule(cfg.lr)
    if warm == 0:
        return main
    ramp = optax.linear_schedule(0.0, cfg.lr, warm)
    # After the warm-up the main schedule counts from the start of training (epochs stay epochs).
    return lambda step: jax.numpy.where(step < warm, ramp(step), main(step))


def weight_decay_mask(params, patterns=NO_DECAY_PATTERNS):
    """Pytree of bools like ``params``: True where weight decay applies (matrices and kernels
    whose path matches none of ``patterns``)."""
    lowered = tuple(p.lower() for p in patterns)

    def decide(path, leaf):
        name = "/".join(str(getattr(k, "key", getattr(k, "idx", k))) for k in path).lower()
        return leaf.ndim >= 2 and not any(p in name for p in lowered)

    return jax.tree_util.tree_map_with_path(decide, params)


def global_norm(tree, *, fused: bool = True) -> jax.Array:
    """The L2 norm of all leaves of ``tree`` together (a float32 scalar).

    ``fused``: one reduction over the concatenated leaves. XLA's CPU compiler emits a kernel per
    reduction, so this compiles several seconds faster than one reduction per leaf for a model's
    ~200 parameter arrays. For replicated trees; an FSDP-sharded tree takes ``fused=False``
    (``optax.tree.norm``, per leaf), since a concatenation would gather its shards."""
    leaves = jax.tree.leaves(tree)
    if not fused or not leaves:
        return optax.tree.norm(tree)
    flat = jnp.concatenate([jnp.ravel(x).astype(jnp.float32) for x in leaves])
    return jnp.sqrt(jnp.sum(jnp.square(flat)))


def clip_by_global_norm(max_norm: float, *, fused: bool = True) -> optax.GradientTransformation:
    """``optax.clip_by_global_norm`` (the same rule and state) with :func:`global_norm`: updates
    whose norm is ``>= max_norm`` are scaled to it."""
    if not fused:
        return optax.clip_by_global_norm(max_norm)

    def update(updates, state, params=None):
        del params
        norm = global_norm(updates)
        keep = norm < max_norm
        return jax.tree.map(lambda t: jnp.where(keep, t, (t / norm.astype(t.dtype)) * max_norm),
                            updates), state

    return optax.GradientTransformation(lambda params: optax.EmptyState(), update)


def learning_rate_table(cfg: OptimConfig, *, steps_per_epoch: int,
                        total_steps: int) -> np.ndarray:
    """float32 (total_steps,): the learning rate of optimiser steps 0 .. total_steps - 1
    (:func:`make_schedule`, evaluated once on the host). The loop feeds entry ``step`` to the
    train step, so the compiled step does not depend on the schedule or the run's length."""
    schedule = make_schedule(cfg, steps_per_epoch=steps_per_epoch, total_steps=total_steps)
    steps = np.arange(total_steps, dtype=np.int32)
    rates = np.asarray(schedule(steps), np.float32)  # a constant schedule gives one scalar
    return np.broadcast_to(rates, steps.shape).copy()


def optimizer_at(cfg: OptimConfig, *, fused_norm: bool = True
                 ) -> Callable[[jax.Array | float], optax.GradientTransformation]:
    """``optimizer(lr)``: the transformation of :func:`make_optimizer` whose learning rate is
    ``lr`` (a scalar, traced in the train step) instead of the schedule. Its state has the same
    layout as :func:`make_optimizer`'s (the learning rate stays a schedule of the step count,
    one that returns ``lr``), so checkpoints of either restore into the other."""
    return lambda lr: _transformation(cfg, lambda count: lr, fused_norm)


def make_optimizer(cfg: OptimConfig, *, steps_per_epoch: int, total_steps: int,
                   fused_norm: bool = True) -> optax.GradientTransformation:
    """Build the optax transformation: [clip] -> [masked decay] -> SGD or AdamW with the
    schedule of :func:`make_schedule` [-> an EMA of the parameters when ``cfg.ema_decay > 0``].

    The decay mask is computed from the parameter tree the transformation is initialised with,
    so the transformation can be built before the model. ``fused_norm``: the clip's
    :func:`global_norm` (False for FSDP-sharded parameters). The train step uses
    :func:`optimizer_at` (the learning rate as an input) with the same state.
    """
    schedule = make_schedule(cfg, steps_per_epoch=steps_per_epoch, total_steps=total_steps)
    return _transformation(cfg, schedule, fused_norm)


def _transformation(cfg: OptimConfig, schedule: optax.Schedule,
                    fused_norm: bool) -> optax.GradientTransformation:
    """The chain of :func:`make_optimizer` with learning rate ``schedule(count)``."""

    def mask(tree):
        return weight_decay_mask(tree, cfg.no_decay_patterns)

    parts = []
    if cfg.clip_norm is not None:
        parts.append(clip_by_global_norm(cfg.clip_norm, fused=fused_norm))
    if cfg.name == "sgd":
        if cfg.weight_decay > 0:
            parts.append(optax.add_decayed_weights(cfg.weight_decay, mask=mask))
        parts.append(optax.sgd(schedule, momentum=cfg.momentum or None, nesterov=cfg.nesterov))
    else:
        parts.append(
            optax.adamw(
                schedule, b1=cfg.b1, b2=cfg.b2, eps=cfg.eps, weight_decay=cfg.weight_decay,
                mask=mask,
            )
        )
    tx = optax.chain(*parts)
    if cfg.ema_decay > 0:
        tx = with_ema(tx, cfg.ema_decay)
    return tx
