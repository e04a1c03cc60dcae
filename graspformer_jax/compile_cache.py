"""JAX's persistent compilation cache: one place that turns it on, for the CLIs, training and
``inference.load``.

The cache folder is ``$GRASPFORMER_JAX_CACHE``, else ``$XDG_CACHE_HOME/graspformer_jax/jax``,
else ``~/.cache/graspformer_jax/jax`` (per user). A compiled program found there is loaded
instead of compiled: a second process that loads the same bundle reaches its first grasps in
well under a second instead of the seconds XLA spends compiling the model.
"""

from __future__ import annotations

import os

import jax

CACHE_ENV = "GRASPFORMER_JAX_CACHE"
#: Programs that compile faster than this are not written to the cache (jax's own knob;
#: ``$JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS`` overrides it, as jax reads it).
MIN_COMPILE_SECONDS = 0.5


def default_cache_dir() -> str:
    """The per-user cache folder (see the module docstring); not created."""
    path = os.environ.get(CACHE_ENV)
    if path:
        return path
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "graspformer_jax", "jax")


def enable_compilation_cache(path: str | None = None) -> str:
    """Turn on JAX's persistent compilation cache in ``path`` (None: :func:`default_cache_dir`)
    and return the folder."""
    path = path or default_cache_dir()
    os.makedirs(path, exist_ok=True)
    min_secs = float(os.environ.get("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS",
                                    MIN_COMPILE_SECONDS))
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", min_secs)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path


def active_cache_dir() -> str | None:
    """The cache folder jax uses now (set by :func:`enable_compilation_cache`, by
    ``$JAX_COMPILATION_CACHE_DIR`` or by the caller), or None."""
    return jax.config.jax_compilation_cache_dir or None


def ensure_compilation_cache(path: str | None = None) -> str:
    """The active cache folder; when none is set, :func:`enable_compilation_cache` ``(path)``.
    An explicit ``path`` always wins."""
    active = active_cache_dir()
    if path is None and active:
        return active
    return enable_compilation_cache(path)
