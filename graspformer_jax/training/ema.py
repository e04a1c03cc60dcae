"""An exponential moving average of the parameters, carried inside the optimiser state.

``with_ema(tx, decay)`` wraps an optax transformation: its state is ``(inner_state, EmaState)``
and every update also moves ``ema <- d * ema + (1 - d) * new_params`` with the parameters after
the update, ``d = min(decay, (1 + t) / (10 + t))`` at update ``t`` (the usual warm-up, so the
first updates are not dominated by the random initialisation). The train step and the
checkpoints need no change: the EMA lives in ``opt_state`` and is saved, restored and resumed
with it. :func:`ema_params` picks it out for validation, evaluation and export
(``checkpoints.restore_ema_params`` from a saved checkpoint).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax


class EmaState(NamedTuple):
    """count: int32 updates averaged; ema: the averaged parameter tree."""

    count: jax.Array
    ema: Any


def ema_decay_at(decay: float, count) -> jax.Array:
    """The decay used at update ``count`` (1-based): ``min(decay, (1 + t) / (10 + t))``."""
    t = jnp.asarray(count, jnp.float32)
    return jnp.minimum(jnp.float32(decay), (1.0 + t) / (10.0 + t))


def with_ema(tx: optax.GradientTransformation, decay: float) -> optax.GradientTransformation:
    """``tx`` plus an EMA of the updated parameters (``0 < decay < 1``); needs ``params`` in
    ``update`` (the train step passes them)."""
    if not 0.0 < decay < 1.0:
        raise ValueError(f"EMA decay must be in (0, 1), got {decay}")

    def init(params):
        return tx.init(params), EmaState(jnp.zeros((), jnp.int32),
                                         jax.tree.map(jnp.asarray, params))

    def update(updates, state, params=None):
        if params is None:
            raise ValueError("with_ema: update needs the parameters")
        inner, ema_state = state
        updates, inner = tx.update(updates, inner, params)
        new_params = optax.apply_updates(params, updates)
        count = ema_state.count + 1
        d = ema_decay_at(decay, count)
        ema = jax.tree.map(lambda e, p: (d * e + (1.0 - d) * p).astype(e.dtype),
                           ema_state.ema, new_params)
        return updates, (inner, EmaState(count, ema))

    return optax.GradientTransformation(init, update)


def find_ema(opt_state) -> EmaState | None:
    """The EmaState inside an optimiser state (None when the run keeps no EMA)."""
    if isinstance(opt_state, EmaState):
        return opt_state
    if isinstance(opt_state, (tuple, list)):
        for part in opt_state:
            found = find_ema(part)
            if found is not None:
                return found
    return None


def ema_params(state) -> Any:
    """The parameters to validate, evaluate and export: the EMA when the run keeps one, else
    the raw ``state.params``."""
    found = find_ema(state.opt_state)
    return state.params if found is None else found.ema
