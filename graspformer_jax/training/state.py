"""The train state: one explicit pytree carried through the jitted train step."""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp
import optax


@flax.struct.dataclass
class TrainState:
    """step: int32 scalar array (optimiser updates done); params: model parameters;
    opt_state: the optax state of ``tx`` (the tx itself lives in the step's closure)."""

    step: jnp.ndarray
    params: dict
    opt_state: optax.OptState


def init_params(model, rng, image_size):
    """Initialise the model's parameters on a (1, S, S, 3) zero image (S or (H, W))."""
    h, w = (image_size, image_size) if isinstance(image_size, int) else tuple(image_size)
    params_rng, drop_rng = jax.random.split(rng)
    images = jnp.zeros((1, h, w, 3), jnp.float32)
    variables = model.init({"params": params_rng, "drop_path": drop_rng}, images, train=False)
    extra = set(variables) - {"params"}
    if extra:
        raise ValueError(
            f"init_params: the model has variable collections {sorted(extra)} besides 'params'; "
            "TrainState carries only params"
        )
    return variables["params"]


def create_train_state(model, tx: optax.GradientTransformation, rng, image_size) -> TrainState:
    """Fresh state: parameters from ``rng`` (image_size S or (H, W)), zeroed optimiser state."""
    params = init_params(model, rng, image_size)
    return TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=tx.init(params))
