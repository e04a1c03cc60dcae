"""Jitted train and eval steps: pure functions over explicit pytrees (no Python-side state)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from graspformer_jax.objective.config import ObjectiveConfig
from graspformer_jax.objective.losses import total_loss
from graspformer_jax.objective.targets import assign_targets
from graspformer_jax.training.state import TrainState

# Iterator batch keys the train step reads (others, e.g. "index", stay outside jit).
BATCH_KEYS = ("image", "grasps", "count", "classes", "valid")
METRIC_KEYS = ("loss", "box", "angle", "class", "conf", "size", "grad_norm", "n_pos")


def _strides_of(outputs) -> tuple[int, ...]:
    return tuple(sorted(int(name.lstrip("s")) for name in outputs))


def make_loss_fn(model, objective_cfg: ObjectiveConfig):
    """loss_fn(params, batch, rng, train) -> (loss, terms): forward, targets, total loss."""
    anchor_scale = float(model.config.anchor_scale)
    n_angle_bins = int(model.config.n_angle_bins)

    def loss_fn(params, batch, rng, train: bool = True):
        images = jnp.asarray(batch["image"]).astype(jnp.float32)
        outputs = model.apply(
            {"params": params}, images, train=train, rngs={"drop_path": rng}
        )
        targets = assign_targets(
            batch["grasps"],
            batch["count"],
            batch["classes"],
            image_size=tuple(images.shape[1:3]),
            strides=_strides_of(outputs),
            anchor_scale=anchor_scale,
            n_angle_bins=n_angle_bins,
            cfg=objective_cfg,
            valid=batch["valid"],
        )
        return total_loss(outputs, targets, objective_cfg, anchor_scale=anchor_scale)

    return loss_fn


def make_train_step(model, tx: optax.GradientTransformation, objective_cfg: ObjectiveConfig):
    """train_step(state, batch, rng) -> (new_state, metrics).

    batch: the iterator's dict (uint8 ``image`` (B, S, S, 3), ``grasps`` (B, G, 5), ``count``,
    ``classes``, ``valid``; other keys are ignored). rng: PRNG key for drop-path (the loop passes
    ``fold_in(base, step)``). The state's buffers are donated: do not reuse the old state.
    metrics: float32 scalars ``loss, box, angle, class, conf, size, grad_norm, n_pos``
    (``size`` is logged even when its weight is 0).
    """
    loss_fn = make_loss_fn(model, objective_cfg)

    def step(state: TrainState, batch, rng):
        (loss, terms), grads = jax.value_and_grad(loss_fn, has_aux=True)(
            state.params, batch, rng, True
        )
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        metrics = {
            "loss": loss,
            "box": terms["box"],
            "angle": terms["angle"],
            "class": terms["class"],
            "conf": terms["conf"],
            "size": terms["size"],
            "grad_norm": optax.tree.norm(grads),
            "n_pos": terms["n_pos"],
        }
        new_state = TrainState(step=state.step + 1, params=params, opt_state=opt_state)
        return new_state, metrics

    jitted = jax.jit(step, donate_argnums=(0,))

    def train_step(state: TrainState, batch, rng):
        missing = [k for k in BATCH_KEYS if k not in batch]
        if missing:
            raise KeyError(f"train_step: batch lacks keys {missing} (has {sorted(batch)})")
        return jitted(state, {k: batch[k] for k in BATCH_KEYS}, rng)

    return train_step


def make_eval_step(model):
    """eval_step(params, images) -> outputs dict of GraspHeadOutput (train=False, jitted).
    images: (B, S, S, 3) uint8 or float in 0..255."""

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

    def run(params, batch):
        return eval_loss_step(params, {k: batch[k] for k in BATCH_KEYS})

    return run
