"""The train step and the eval steps: pure functions over explicit pytrees (no Python state).

``make_train_step`` returns a plain function; the loop jits it once, with its shardings and
donation, through ``sharding.shard_train_step`` (one path for one device and for many).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import optax

from graspformer_jax.configs import LOSS_TERMS, ObjectiveConfig
from graspformer_jax.data.shards import NEGATIVE_FIELDS
from graspformer_jax.models.levels import STRIDES
from graspformer_jax.objective.losses import loss_normalizers, total_loss
from graspformer_jax.objective.targets import assign_targets
from graspformer_jax.training import precision, sharding
from graspformer_jax.training.optim import global_norm
from graspformer_jax.training.sharding import split_microbatches
from graspformer_jax.training.state import TrainState

#: Iterator batch keys the train step reads (others, e.g. "index", stay on the host).
BATCH_KEYS = ("image", "grasps", "count", "classes", "valid")
#: Keys it reads when the batch has them (hard negatives, ``objective.hard_negative_weight``).
OPTIONAL_BATCH_KEYS = NEGATIVE_FIELDS


def step_inputs(batch: dict) -> dict:
    """The part of an iterator batch that goes into the jitted step (``BATCH_KEYS`` and those
    of ``OPTIONAL_BATCH_KEYS`` it has)."""
    missing = [k for k in BATCH_KEYS if k not in batch]
    if missing:
        raise KeyError(f"train step: batch lacks keys {missing} (has {sorted(batch)})")
    return {k: batch[k] for k in (*BATCH_KEYS, *OPTIONAL_BATCH_KEYS) if k in batch}


def make_targets_fn(model_cfg, objective_cfg: ObjectiveConfig):
    """targets(batch, image_hw) -> ``{level: LevelTargets}`` of a batch (jnp, in jit)."""

    def targets(batch, image_hw):
        negatives = None
        if objective_cfg.uses_negatives:
            if "negatives" not in batch:
                raise KeyError("train step: objective.hard_negative_weight is set but the batch "
                               "has no negatives (the iterator needs include_negatives=True)")
            negatives = (batch["negatives"], batch["neg_count"])
        return assign_targets(batch["grasps"], batch["count"], batch["classes"],
                              image_size=image_hw, strides=STRIDES,
                              anchor_scale=float(model_cfg.anchor_scale),
                              n_angle_bins=int(model_cfg.n_angle_bins), cfg=objective_cfg,
                              valid=batch["valid"], negatives=negatives)

    return targets


def make_loss_fn(model, objective_cfg: ObjectiveConfig):
    """loss_fn(params, batch, rng, train, normalizers=None) -> (loss, terms): forward,
    targets, total loss. ``normalizers`` (see ``losses.total_loss``) default to the batch's."""
    targets_of = make_targets_fn(model.config, objective_cfg)
    anchor_scale = float(model.config.anchor_scale)

    def loss_fn(params, batch, rng, train: bool = True, normalizers=None):
        images = jnp.asarray(batch["image"]).astype(jnp.float32)
        outputs = model.apply({"params": params}, images, train=train, rngs={"drop_path": rng})
        targets = targets_of(batch, tuple(images.shape[1:3]))
        return total_loss(outputs, targets, objective_cfg, anchor_scale=anchor_scale,
                          normalizers=normalizers)

    return loss_fn


def batch_normalizers(targets_of, objective_cfg: ObjectiveConfig, batch) -> dict:
    """The loss normalisers of a whole batch, from its targets alone (no forward pass)."""
    targets = targets_of(batch, tuple(batch["image"].shape[1:3]))
    n_pos = sum(jnp.sum(t.positive) for t in targets.values())
    conf_cells = sum(jnp.sum(t.cell_weight) for t in targets.values())
    return loss_normalizers(n_pos, conf_cells, objective_cfg)


def make_grad_fn(model, objective_cfg: ObjectiveConfig, microbatches: int = 1, mesh=None):
    """grads(params, batch, rng) -> ((loss, terms), grads) of the whole batch.

    With ``microbatches`` k > 1 the batch is cut into k slices (``split_microbatches``) whose
    gradients are summed in a ``lax.scan``: each slice's loss is normalised by the whole batch's
    counts, so the sum is the whole batch's loss and gradient (up to float rounding), at the
    activation memory of one slice. Each slice draws its own drop-path masks.
    """
    value_and_grad = jax.value_and_grad(make_loss_fn(model, objective_cfg), has_aux=True)
    if microbatches == 1:
        return lambda params, batch, rng: value_and_grad(params, batch, rng, True)
    targets_of = make_targets_fn(model.config, objective_cfg)

    def grads(params, batch, rng):
        norms = batch_normalizers(targets_of, objective_cfg, batch)
        slices = split_microbatches(batch, microbatches, mesh)
        rngs = jax.random.split(rng, microbatches)

        def add_slice(total, inputs):
            part = value_and_grad(params, *inputs, True, norms)
            return jax.tree.map(jnp.add, total, part), None

        first = jax.tree.map(lambda x: x[0], (slices, rngs))
        shapes = jax.eval_shape(lambda p, b, r, n: value_and_grad(p, b, r, True, n), params,
                                *first, norms)
        zeros = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
        total, _ = jax.lax.scan(add_slice, zeros, (slices, rngs))
        return total

    return grads


def make_train_step(model, optimizer: Callable[[jax.Array], optax.GradientTransformation],
                    objective_cfg: ObjectiveConfig, *, microbatches: int = 1, mesh=None):
    """train_step(state, batch, rng, lr) -> (new_state, metrics), a plain (not jitted) function.

    batch: ``step_inputs`` of an iterator batch (uint8 ``image`` (B, S, S, 3), ``grasps``
    (B, G, 5), ``count``, ``classes``, ``valid``). rng: PRNG key for drop-path (the loop passes
    ``fold_in(base, step)``). lr: float32 scalar, this step's learning rate (the loop reads it
    from ``optim.learning_rate_table``); ``optimizer(lr)`` is the update
    (``optim.optimizer_at``). The learning rate is an input, not a constant of the trace, so
    runs that differ only in schedule or length share one compiled step. The model computes in
    ``model.config.dtype`` (``precision.training_model``); ``microbatches`` see
    :func:`make_grad_fn`. metrics: float32 scalars ``loss`` (the weighted total), the
    unweighted ``LOSS_TERMS``, ``grad_norm``, ``n_pos``.
    """
    grads_of = make_grad_fn(precision.training_model(model), objective_cfg, microbatches, mesh)
    fused_norm = sharding.params_replicated(mesh)  # the norm of optim.global_norm

    def train_step(state: TrainState, batch, rng, lr):
        (loss, terms), grads = grads_of(state.params, batch, rng)
        updates, opt_state = optimizer(lr).update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        metrics = {"loss": loss, **{t: terms[t] for t in LOSS_TERMS},
                   "grad_norm": global_norm(grads, fused=fused_norm), "n_pos": terms["n_pos"]}
        return TrainState(step=state.step + 1, params=params, opt_state=opt_state), metrics

    return train_step


def make_eval_step(model):
    """eval_step(params, images) -> outputs dict of GraspHeadOutput (train=False, jitted,
    float32). images: (B, S, S, 3) uint8 or float in 0..255."""

    @jax.jit
    def eval_step(params, images):
        images = jnp.asarray(images).astype(jnp.float32)
        return model.apply({"params": params}, images, train=False)

    return eval_step


def make_eval_loss_step(model, objective_cfg: ObjectiveConfig):
    """eval_loss_step(params, batch) -> terms (validation losses, no drop-path, jitted)."""
    loss_fn = make_loss_fn(model, objective_cfg)

    @jax.jit
    def eval_loss_step(params, batch):
        _, terms = loss_fn(params, batch, jax.random.PRNGKey(0), False)
        return terms

    return lambda params, batch: eval_loss_step(params, step_inputs(batch))
