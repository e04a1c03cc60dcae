"""Shared test helpers, and one persistent XLA compilation cache for the whole session.

Many tests build a fresh ``loop.setup`` (a new ``jax.jit``) for the same tiny model, in this
process or in subprocesses (kill-and-resume, sharded and multi-process
runs, the CLIs): the cache compiles each distinct program once. It lives in a temporary folder
of its own (never the user's ``~/.cache``), is set through the environment before jax is
imported so that subprocesses inherit it, and is removed at exit by the process
that made it. A cached executable is the same compiled program, so bit-for-bit comparisons
between runs are unaffected.

The tests' programs are compile-bound (tiny models, a few steps each), so they are compiled at
LLVM optimisation level 0 (``--xla_backend_optimization_level=0``) and with XLA:CPU's older
elemental emitters instead of its fusion emitters (``--xla_cpu_use_fusion_emitters=false``),
both appended to any ``XLA_FLAGS`` and inherited by subprocesses. On this 2-core CPU level 0
makes the test model's train step compile 2.2x faster (and run 2.4x slower); the elemental
emitters then take its compile from about 24 to 15 s and a tiny 2-step run from about 63 to
40 s. Users' runs, the CV and the benchmarks keep XLA's defaults."""

import atexit
import os
import shutil
import tempfile

from tiny import ELEMENTAL_EMITTERS, LLVM_O0

if "GRASPFORMER_TESTS_JAX_CACHE" not in os.environ:  # the first pytest process: make the cache
    _CACHE = tempfile.mkdtemp(prefix="graspformer-tests-jax-cache-")
    atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)
    os.environ["GRASPFORMER_TESTS_JAX_CACHE"] = _CACHE
_CACHE = os.environ["GRASPFORMER_TESTS_JAX_CACHE"]
os.environ["JAX_COMPILATION_CACHE_DIR"] = _CACHE
# every program, however small: each subprocess would otherwise recompile the dozens of
# sub-second programs a run dispatches (a tiny run in a new process with a warm cache: 59 -> 52 s,
# measured on this 2-core machine while it was busy)
os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
os.environ["GRASPFORMER_JAX_CACHE"] = _CACHE  # the CLIs' enable_compilation_cache()
# two workers on one GPU (a machine without JAX_PLATFORMS=cpu): each takes memory as it needs it
# instead of preallocating most of the device, which would leave the other none
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
for _flag in (LLVM_O0, ELEMENTAL_EMITTERS):
    if _flag not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_flag}".strip()

import jax  # noqa: E402  (after the cache variables, which jax reads at import)
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from graspformer_jax.training.checkpoints import abstract_params  # noqa: E402

# The modules that take longest (wall seconds on 2 cores with two workers, docs/testing.md),
# longest first. pyproject's addopts run the suite on two pytest-xdist workers that take whole
# modules in collection order ("--dist loadfile --no-loadscope-reorder"): these start at once
# and the short modules fill in at the end, so both workers finish together.
LONGEST_FIRST = (
    "test_end_to_end.py", "test_loop.py", "test_loop_sharded.py", "test_device_check.py",
    "test_cv.py", "test_inference.py", "test_onnx.py", "test_train_cli.py", "test_readme.py",
    "test_step.py",
    "test_sweep.py", "test_cv_ensemble.py", "test_distributed.py", "test_vmrd_training.py",
    "test_swin.py", "test_detector.py",
)


def pytest_collection_modifyitems(items):
    """The :data:`LONGEST_FIRST` modules first, in that order; the rest (and every module's
    own tests) keep their order."""
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))


@pytest.fixture(scope="session")
def random_params():
    """``random_params(model_cfg, size, seed=0)``: parameters of the right shapes for ``size``²
    inputs without running ``model.init`` (norm scales near 1, everything else near 0)."""

    def make(model_cfg, size, seed=0):
        rng = np.random.default_rng(seed)

        def leaf(path, a):
            base = 1.0 if "scale" in jax.tree_util.keystr(path) else 0.0
            return (base + 0.05 * rng.standard_normal(a.shape)).astype(a.dtype)

        return jax.tree_util.tree_map_with_path(leaf, abstract_params(model_cfg, size))

    return make
