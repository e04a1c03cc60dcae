"""Where a fresh run's parameters start (``init_from``, ``init_scope``): the encoder of
imported Swin weights (``experiments.import_swin``'s directory or ``.npz``) or of another
training run's final parameters (pretraining on one dataset, fine-tuning on another), or every
parameter of a run of the same model (``init_scope="all"``).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from graspformer_jax.configs import ConfigError, TrainConfig
from graspformer_jax.models import import_weights
from graspformer_jax.training.checkpoints import (
    CheckpointError,
    check_params_match,
    open_for_inference,
)


def check_start(cfg: TrainConfig) -> None:
    """ConfigError for a start the loop cannot make on its own: ``init_scope=all`` with
    nothing to start from, or ``pretrain.source`` without the pretraining's ``init_from``
    (``studies.pretrain.train`` trains it first and sets it; ``experiments.train`` does so)."""
    if cfg.init_from:
        return
    if cfg.pretrain.source is not None:
        raise ConfigError(f"pretrain.source={cfg.pretrain.source}: the pretraining runs before "
                          "the loop; train with graspformer_jax.studies.pretrain.train "
                          "(python -m experiments.train does)")
    if cfg.init_scope == "all":
        raise ConfigError("init_scope=all: nothing to start from; set init_from=WORKDIR "
                          "or pretrain.source")


def is_imported_encoder(path: Path) -> bool:
    """True for an ``experiments.import_swin`` directory or its ``.npz`` (an encoder only)."""
    return path.suffix == ".npz" or (path / import_weights.ENCODER_FILE).is_file()


def encoder_params_of(init_from: str) -> tuple[dict, str]:
    """``(encoder tree, what it is)`` of ``init_from``: an ``experiments.import_swin`` directory
    or its ``.npz``, or a training workdir / ``checkpoints/`` / step folder, whose final (latest)
    parameters' encoder is taken (pretraining on one dataset, fine-tuning on another)."""
    path = Path(init_from)
    if is_imported_encoder(path):
        return import_weights.load_encoder_params(path), "imported weights"
    try:
        found = open_for_inference(path, which="latest")
    except CheckpointError as err:
        raise import_weights.WeightImportError(
            f"{path}: no imported encoder here ({import_weights.ENCODER_FILE}; run python -m "
            "experiments.import_swin --src CKPT --config NAME --out DIR) and no training "
            f"run's checkpoint either ({err})") from err
    encoder = jax.tree.map(np.asarray, found.params["encoder"])
    return encoder, f"the {found.origin['params']} parameters of step {found.origin['step']}"


def params_from(init_from: str, params: Any, log: Callable[[str], None], *,
                scope: str = "encoder") -> Any:
    """``params`` with the encoder subtree of ``init_from`` (:func:`encoder_params_of`), or
    (``scope="all"``) all of its final parameters (:func:`all_params_of`)."""
    if scope == "all":
        return all_params_of(init_from, params, log)
    encoder, what = encoder_params_of(init_from)
    try:
        merged = import_weights.merge_encoder_params(params, encoder)
    except import_weights.WeightImportError as err:
        raise import_weights.WeightImportError(f"{init_from}: {err}") from err
    log(f"init: {len(jax.tree.leaves(encoder))} encoder arrays from {init_from} ({what})")
    return merged


def all_params_of(init_from: str, params: Any, log: Callable[[str], None]) -> Any:
    """The final (latest) parameters of the training run ``init_from``, in the dtypes of
    ``params``, whose every array they must match by path and shape."""
    path = Path(init_from)
    if is_imported_encoder(path):
        raise ConfigError(f"{path}: imported weights hold an encoder only; init_scope=all needs "
                          "a training workdir of the same model (or init_scope=encoder)")
    try:
        found = open_for_inference(path, which="latest")
        check_params_match(found.params, params, f"{path} (init_scope=all)")
    except CheckpointError as err:
        raise CheckpointError(f"init_scope=all: {err}") from err
    loaded = jax.tree.map(lambda new, old: jnp.asarray(new, dtype=old.dtype),
                          found.params, params)
    log(f"init: all {len(jax.tree.leaves(loaded))} arrays from {init_from} (the "
        f"{found.origin['params']} parameters of step {found.origin['step']})")
    return loaded
