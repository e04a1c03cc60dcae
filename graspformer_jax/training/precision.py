"""Mixed precision: bfloat16 (or float16) compute with float32 parameters and optimiser state.

The policy is the usual one for GPUs and TPUs: the master parameters, the gradients and the
optimiser state stay float32; the forward and backward passes run in the compute dtype; the
model's outputs are cast back to float32 before the loss (log-sum-exp, IoU) is computed.

``model.dtype`` in the config (``--set model.dtype=bfloat16``) turns it on for the train step:
``training_model`` wraps the detector in :class:`MixedPrecisionModel`, whose ``apply`` casts the
float32 parameters and the inputs to the compute dtype inside the differentiated function, so
that the gradient of the cast brings the cotangents back to float32. Validation, evaluation and
export run the plain float32 model.

On this CPU bfloat16 is slower than float32 (no native bf16 matmul in XLA's CPU backend); the
option exists for accelerators and is tested here for agreement only.
"""

from __future__ import annotations

import typing
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from graspformer_jax.configs.model import Dtype

#: The compute dtypes ``model.dtype`` may name, as jnp dtypes.
DTYPES = {name: getattr(jnp, name) for name in typing.get_args(Dtype)}


def resolve_dtype(dtype: str | Any) -> Any:
    """``"float32"`` / ``"bfloat16"`` / ``"float16"`` (or a dtype) -> the jnp dtype."""
    if isinstance(dtype, str):
        if dtype not in DTYPES:
            raise ValueError(f"unknown compute dtype {dtype!r}; known: {sorted(DTYPES)}")
        return DTYPES[dtype]
    return jnp.dtype(dtype).type


def cast_floating(tree: Any, dtype: Any) -> Any:
    """Cast every floating-point leaf of ``tree`` to ``dtype``; integer and bool leaves stay."""
    dtype = resolve_dtype(dtype)

    def cast(leaf):
        if hasattr(leaf, "dtype") and jnp.issubdtype(leaf.dtype, jnp.floating):
            return leaf.astype(dtype)
        return leaf

    return jax.tree.map(cast, tree)


def mixed_precision_apply(apply_fn: Callable, compute_dtype: Any) -> Callable:
    """Wrap ``apply_fn(variables, inputs, *args, **kwargs)`` to run in ``compute_dtype``.

    Float parameters and float inputs are cast to ``compute_dtype`` (uint8 images are cast too,
    exactly: 0..255 are representable in bf16); every floating output comes back as float32.
    With ``compute_dtype`` float32 the wrapper changes nothing.
    """
    dtype = resolve_dtype(compute_dtype)
    if dtype == jnp.float32:
        return apply_fn

    def apply(variables, inputs, *args, **kwargs):
        variables = cast_floating(variables, dtype)
        inputs = jnp.asarray(inputs).astype(dtype)
        outputs = apply_fn(variables, inputs, *args, **kwargs)
        return cast_floating(outputs, jnp.float32)

    return apply


class MixedPrecisionModel:
    """A Flax module stand-in whose ``apply`` computes in ``compute_dtype``; ``init`` unchanged.

    Lets code that takes a model (``make_train_step(model, ...)``) train in bf16 without the
    modules knowing about dtypes. Every other attribute is the wrapped module's.
    """

    def __init__(self, module: Any, compute_dtype: Any):
        self.module = module
        self.compute_dtype = resolve_dtype(compute_dtype)
        self.apply = mixed_precision_apply(module.apply, self.compute_dtype)

    def init(self, *args, **kwargs):
        return self.module.init(*args, **kwargs)

    def __getattr__(self, name):
        return getattr(self.module, name)


def training_model(model: Any) -> Any:
    """The model the train step differentiates: ``model`` in its config's compute ``dtype``
    (a :class:`MixedPrecisionModel` unless that is float32)."""
    dtype = model.config.dtype
    return model if dtype == "float32" else MixedPrecisionModel(model, dtype)
