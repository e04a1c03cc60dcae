"""The JAX side of the alternating benchmark: cases, their model FLOPs, and a worker main.

Cases (each built, compiled and warmed up on ``setup``; one call per ``time``):

* ``matmul_2048``: a jitted 2048^2 float32 matmul, the machine's practical limit;
* ``encoder_forward_b1`` / ``_b8``, ``encoder_train_b8``: ``SwinEncoder(swin_config("swin_t"))``
  at 224^2, the same work as bench_torch.py's timm cases (random-normal NHWC input, loss = sum
  over the three maps of ``mean(x**2)``, SGD momentum 0.9, stochastic depth on in training);
* ``detector_forward_b8``, ``detector_train_b8``: the whole swin_t detector (encoder + decoder +
  heads) and its real train step (targets + loss + backward + the paper's SGD), uint8 input;
* ``cpu_train_b8``: the train step that the CPU recipe ``cornell_sample_cpu`` runs (swin_cpu,
  window 5, 160 px, batch 8, its AdamW + clipping).

``model_gflop`` counts 2 FLOPs per multiply-add of every ``dot_general`` / convolution in the
function's jaxpr (backward included for train steps), independently of how XLA fuses them;
elementwise work is not counted. Run as a worker: ``python benchmarks/jax_cases.py --serve``.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
# BENCH_TREE: the project tree to benchmark (default this checkout), e.g. an older commit
# unpacked with ``git archive`` to compare against in the same run.
sys.path[:0] = [str(HERE), os.environ.get("BENCH_TREE", str(HERE.parent))]

from alternate import Case, serve  # noqa: E402

SIZE = 224


def jaxpr_dot_flops(jaxpr) -> float:
    """2 x multiply-adds of all dot_general / conv_general_dilated ops in a (closed) jaxpr,
    recursing into sub-jaxprs (pjit, remat, custom_jvp/vjp; scan bodies times their length)."""
    from jax.extend.core import jaxprs_in_params

    jaxpr = getattr(jaxpr, "jaxpr", jaxpr)
    total = 0.0
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        if name == "dot_general":
            (lc, _), _ = eqn.params["dimension_numbers"]
            lhs = eqn.invars[0].aval.shape
            out = eqn.outvars[0].aval.shape
            total += 2.0 * math.prod(out) * math.prod(lhs[d] for d in lc)
        elif name == "conv_general_dilated":
            rhs = eqn.invars[1].aval.shape
            spec = eqn.params["dimension_numbers"].rhs_spec  # (out, in, spatial...)
            per_out = rhs[spec[1]] * math.prod(rhs[d] for d in spec[2:])
            total += 2.0 * math.prod(eqn.outvars[0].aval.shape) * per_out
        repeat = eqn.params.get("length", 1) if name == "scan" else 1
        for sub in jaxprs_in_params(eqn.params):
            total += repeat * jaxpr_dot_flops(sub)
    return total


def compile_fn(fn, args: tuple, carry_state: bool):
    """``jax.jit(fn)`` (argument 0 donated for a state) lowered and compiled for ``args``."""
    import jax

    return jax.jit(fn, donate_argnums=(0,) if carry_state else ()).lower(*args).compile()


def blocking_call(compiled, args: tuple, carry_state: bool):
    """A no-argument call of ``compiled`` that waits for its result; a returned state is fed
    back in (its input buffers were donated)."""
    import jax

    holder = {"args": args}

    def call():
        out = compiled(*holder["args"])
        if carry_state:
            holder["args"] = (out[0], *holder["args"][1:])
        jax.block_until_ready(out)

    return call


def _prepared(fn, args: tuple, carry_state: bool) -> Case:
    """Compile ``fn(*args)`` (timed), count its model FLOPs, return a blocking call."""
    import time

    import jax

    flops = jaxpr_dot_flops(jax.make_jaxpr(fn)(*args))
    start = time.perf_counter()
    compiled = compile_fn(fn, args, carry_state)
    compile_s = time.perf_counter() - start
    return Case(blocking_call(compiled, args, carry_state),
                {"model_gflop": flops / 1e9, "compile_s": compile_s})


def matmul_fn():
    import jax
    import jax.numpy as jnp

    n = 2048
    a, b = (jax.random.normal(k, (n, n), jnp.float32) for k in jax.random.split(jax.random.key(0)))
    return jnp.matmul, (a, b), False


def _swin_config(name):
    """The named SwinConfig of the benchmarked tree: ``graspformer_jax.configs`` since the
    package restructure, ``graspformer_jax.models.swin`` in older trees (such as the pre-speed
    tree used as ``--variant base,TREE,``; only the encoder cases run there). A detector
    config gives its encoder."""
    if not isinstance(name, str):
        return name.encoder
    try:
        from graspformer_jax.models.swin import swin_config
    except ImportError:
        from graspformer_jax.configs import swin_config
    return swin_config(name)


def in_benchmarked_tree(module) -> bool:
    """Whether ``module`` comes from the benchmarked tree's package. An editable install of the
    project resolves a submodule that an older tree lacks from the installed checkout instead
    (an older tree would silently get a newer ``host_memory``)."""
    import graspformer_jax

    package = Path(graspformer_jax.__file__).resolve().parent
    return Path(module.__file__).resolve().is_relative_to(package)


def _encoder_and_images(batch: int, name: str = "swin_t", size: int = SIZE):
    import jax
    import jax.numpy as jnp
    import numpy as np

    from graspformer_jax.models.swin import SwinEncoder

    encoder = SwinEncoder(_swin_config(name))
    x = np.random.default_rng(0).normal(size=(batch, size, size, 3)).astype(np.float32)
    params = jax.jit(lambda: encoder.init(jax.random.PRNGKey(0), jnp.zeros((1, size, size, 3))))()
    return encoder, params["params"], jnp.asarray(x)


def encoder_forward_fn(batch: int, name: str = "swin_t", size: int = SIZE):
    encoder, params, x = _encoder_and_images(batch, name, size)
    return (lambda p, x: encoder.apply({"params": p}, x)), (params, x), False


def encoder_train_fn(batch: int, dtype: str = "float32", name: str = "swin_t",
                     size: int = SIZE):
    """The toy-loss encoder train step that timm's worker also runs; ``dtype`` bfloat16: the
    project's mixed-precision policy (``training.precision``: float32 parameters and update,
    bf16 forward and backward), the counterpart of timm under AMP bf16."""
    import jax
    import jax.numpy as jnp
    import optax

    encoder, params, x = _encoder_and_images(batch, name, size)
    tx = optax.sgd(1e-3, momentum=0.9)
    rng = jax.random.PRNGKey(1)
    apply = encoder.apply
    if dtype != "float32":
        from graspformer_jax.training.precision import mixed_precision_apply

        apply = mixed_precision_apply(encoder.apply, dtype)

    def step(carry, x, rng):
        p, opt = carry

        def loss_fn(p):
            out = apply({"params": p}, x, train=True, rngs={"drop_path": rng})
            return sum(jnp.mean(jnp.square(o)) for o in out.values())

        grads = jax.grad(loss_fn)(p)
        updates, opt = tx.update(grads, opt, p)
        return (optax.apply_updates(p, updates), opt), None

    return step, ((params, tx.init(params)), x, rng), True


def detector_forward_fn(batch: int):
    import jax
    import jax.numpy as jnp
    from bench_model import model_config, synthetic_batch

    from graspformer_jax.models.detector import GraspDetector
    from graspformer_jax.training.state import init_params

    model = GraspDetector(model_config("swin_t"))
    params = jax.jit(lambda: init_params(model, jax.random.PRNGKey(0), SIZE))()
    images = jnp.asarray(synthetic_batch(batch, SIZE)["image"])
    return (lambda p, x: model.apply({"params": p}, x)), (params, images), False


def _train_step_fn(model, optim, objective, size: int, batch: int):
    """The project's own train step (``training.step.make_train_step``) on a synthetic batch,
    at ``optim``'s peak learning rate."""
    import jax
    import numpy as np
    from bench_model import synthetic_batch

    from graspformer_jax.training.optim import optimizer_at
    from graspformer_jax.training.state import create_train_state
    from graspformer_jax.training.step import make_train_step

    optimizer = optimizer_at(optim)
    step = make_train_step(model, optimizer, objective)
    state = jax.jit(lambda: create_train_state(model, optimizer(0.0), jax.random.PRNGKey(0),
                                               size))()
    args = (state, synthetic_batch(batch, size), jax.random.PRNGKey(1), np.float32(optim.lr))
    return step, args, True


def detector_train_fn(batch: int):
    from bench_model import model_config

    from graspformer_jax.configs import ObjectiveConfig, get_recipe
    from graspformer_jax.models.detector import GraspDetector

    return _train_step_fn(GraspDetector(model_config("swin_t")), get_recipe("paper").optim,
                          ObjectiveConfig(), SIZE, batch)


def cpu_recipe_train_fn(batch: int):
    """The cornell_sample_cpu recipe's model, optimiser and objective at its image size."""
    from graspformer_jax.configs import build_config
    from graspformer_jax.models.detector import GraspDetector

    cfg = build_config("cornell_sample_cpu")
    return _train_step_fn(GraspDetector(cfg.model), cfg.optim, cfg.objective,
                          cfg.data.image_size, batch)


# case name -> () -> (function, example arguments, whether argument 0 is a donated state)
FUNCTIONS = {
    "matmul_2048": matmul_fn,
    "encoder_forward_b1": lambda: encoder_forward_fn(1),
    "encoder_forward_b8": lambda: encoder_forward_fn(8),
    "encoder_train_b8": lambda: encoder_train_fn(8),
    "detector_forward_b8": lambda: detector_forward_fn(8),
    "detector_train_b8": lambda: detector_train_fn(8),
    "cpu_train_b8": lambda: cpu_recipe_train_fn(8),
}
BUILDERS = {name: (lambda make=make: _prepared(*make())) for name, make in FUNCTIONS.items()}


def info() -> dict:
    import jax

    return {"framework": "jax", "jax": jax.__version__, "devices": len(jax.devices()),
            "backend": jax.default_backend(), "threads": os.cpu_count(),
            "xla_flags": os.environ.get("XLA_FLAGS", ""),
            "tree": str(Path(__import__("graspformer_jax").__file__).resolve().parent.parent)}


def retain_memory_as_the_cli_does() -> bool:
    """What ``experiments.train`` does before JAX starts (``host_memory.retain_freed_memory``),
    unless ``BENCH_RETAIN_MEMORY=0`` (to measure the difference) or the tree predates it."""
    if os.environ.get("BENCH_RETAIN_MEMORY", "1") == "0":
        return False
    try:
        from graspformer_jax import host_memory
    except ImportError:
        return False
    return in_benchmarked_tree(host_memory) and host_memory.retain_freed_memory()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--serve", action="store_true", help="run as a benchmark worker")
    args = parser.parse_args()
    if not args.serve:
        parser.error("this module is a worker: run bench_model.py, or give --serve")
    retained = retain_memory_as_the_cli_does()
    serve(BUILDERS, lambda: {**info(), "retain_freed_memory": retained})


if __name__ == "__main__":
    main()
