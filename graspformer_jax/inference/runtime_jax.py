"""The XLA runtime of a bundle: its ``jax.export`` function (``inference.jaxexport``), jitted,
with the parameters (``params.msgpack``) on the device; compiled programs go to JAX's
persistent cache (``compile_cache``), so a second process loads instead of compiling."""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np
from flax import serialization
from jax import export

from graspformer_jax import compile_cache
from graspformer_jax.inference.bundle import (
    EXPORTED_FILE,
    PARAMS_FILE,
    BundleFunction,
    InferenceError,
    bundle_file,
)


def _check_params_fit(params, exported, where: str) -> None:
    flat, tree = jax.tree_util.tree_flatten(params)
    expected_tree = exported.in_tree.children()[0].children()[0]
    if tree != expected_tree:
        raise InferenceError(f"{where}: the parameter tree does not fit the exported function")
    avals = exported.in_avals[: len(flat)]
    for i, (a, b) in enumerate(zip(flat, avals, strict=True)):
        if tuple(np.shape(a)) != tuple(b.shape):
            raise InferenceError(f"{where}: parameter {i} has shape {np.shape(a)}, the exported "
                                 f"function expects {tuple(b.shape)}")


def open_function(directory: Path, meta: dict, cache: bool | str = True) -> BundleFunction:
    """The bundle's exported function and parameters. ``cache``: JAX's persistent compilation
    cache: True uses the folder already set, else the per-user one; a path uses that folder;
    False leaves jax's settings alone."""
    if cache:
        compile_cache.ensure_compilation_cache(None if cache is True else str(cache))
    exported_path = bundle_file(directory, meta, "exported", EXPORTED_FILE)
    params_path = bundle_file(directory, meta, "params", PARAMS_FILE)
    try:
        exported = export.deserialize(bytearray(exported_path.read_bytes()))
    except Exception as err:  # flatbuffers / version errors come in several types
        raise InferenceError(f"{exported_path}: cannot deserialize the exported function "
                             f"({type(err).__name__}: {err})") from err
    try:
        params = serialization.msgpack_restore(params_path.read_bytes())
    except Exception as err:
        raise InferenceError(f"{params_path}: cannot read the parameters ({err})") from err
    _check_params_fit(params, exported, str(params_path))
    image_aval = exported.in_avals[-1]
    s = int(meta["image_size"])
    if tuple(image_aval.shape[1:]) != (s, s, 3):
        raise InferenceError(f"{directory}: bundle.json says image size {s}, the exported "
                             f"function takes {image_aval.shape}")
    batch = image_aval.shape[0]
    # The parameters go to the device once and the call is jitted: a host pytree passed on
    # every call is copied again each time (batch 1 on this CPU: 99.5 ms against 43 ms).
    return BundleFunction(jax.jit(exported.call), jax.device_put(params),
                          int(batch) if isinstance(batch, int) else None)
