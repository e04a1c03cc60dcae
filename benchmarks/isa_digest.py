"""Does the vector unit XLA compiles for change the arithmetic? The recipe's detector, its loss
and gradient on a fixed input, computed once per instruction-set ceiling
(``XLA_FLAGS=--xla_cpu_max_isa=...``, each in its own process), compared bit for bit.

    python benchmarks/isa_digest.py [--recipe cornell_jacquard_cpu] [--batch 2]

Writes ``benchmarks/results/isa_digest.json`` and ``.md``. Equal digests mean the same bits;
docs/accuracy.md says what a different digest does to a training run (it trains as another
seed would). Ceilings above what the CPU has are left out.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import machine_info, markdown_table, write_results  # noqa: E402

from graspformer_jax.environment import VECTOR_UNITS  # noqa: E402

CEILINGS = (None, "SSE4_2", "AVX", "AVX2", "AVX512")  # None: XLA's own choice for this CPU
NEEDS = {"SSE4_2": "sse4_2", "AVX": "avx", "AVX2": "avx2", "AVX512": "avx512f"}


def child(recipe: str, batch: int) -> dict:
    """``{"loss": float, "digest": hex}`` of the detector's sum-of-squares output loss and its
    gradient (sha256 over the gradient leaves' bytes) on a seeded random input."""
    import hashlib

    import jax
    import jax.numpy as jnp
    import numpy as np

    from graspformer_jax import configs as config_lib
    from graspformer_jax.models.detector import GraspDetector

    cfg = config_lib.build_config(recipe, [])
    model = GraspDetector(cfg.model)
    size = cfg.data.image_size
    images = jax.random.normal(jax.random.key(0), (batch, size, size, 3))
    variables = model.init(jax.random.key(1), images)

    def loss(v):
        return sum(jnp.sum(jnp.square(x)) for x in jax.tree.leaves(model.apply(v, images)))

    value, grads = jax.jit(jax.value_and_grad(loss))(variables)
    digest = hashlib.sha256()
    for leaf in jax.tree.leaves(grads):
        digest.update(np.asarray(leaf).tobytes())
    return {"loss": float(value), "digest": digest.hexdigest()[:16]}


def run_ceiling(ceiling: str | None, recipe: str, batch: int) -> dict:
    """:func:`child` in a fresh process under the ceiling ``ceiling`` (None: no flag)."""
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    env.pop("XLA_FLAGS", None)
    if ceiling:
        env["XLA_FLAGS"] = f"--xla_cpu_max_isa={ceiling}"
    proc = subprocess.run([sys.executable, __file__, "--child", "--recipe", recipe,
                           "--batch", str(batch)], env=env, capture_output=True, text=True,
                          check=False, timeout=900)
    if proc.returncode != 0:
        raise SystemExit(f"error: ceiling {ceiling}: the child failed: {proc.stderr[-500:]}")
    return {"ceiling": ceiling or "none (default)",
            **json.loads(proc.stdout.strip().splitlines()[-1])}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--recipe", default="cornell_jacquard_cpu")
    parser.add_argument("--batch", type=int, default=2)
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(child(args.recipe, args.batch)))
        return
    machine = machine_info()
    widest = machine["cpu"]["vector"]  # ceilings at or below the CPU's widest unit run
    below = VECTOR_UNITS[VECTOR_UNITS.index(widest):] if widest in VECTOR_UNITS else ()
    rows = []
    for ceiling in CEILINGS:
        if ceiling and NEEDS[ceiling] not in below:
            continue
        rows.append(run_ceiling(ceiling, args.recipe, args.batch))
        default = rows[0]["digest"]
        rows[-1]["same_bits_as_default"] = rows[-1]["digest"] == default
        print(f"{rows[-1]['ceiling']}: loss {rows[-1]['loss']!r}, gradient digest "
              f"{rows[-1]['digest']}", flush=True)
    table = (f"Machine: {machine.get('cpu_model')} ({machine['cpu'].get('vector')}), "
             f"jax {machine['jax']}; recipe {args.recipe}, batch {args.batch}.\n\n"
             + markdown_table([{**r, "loss": repr(r["loss"])} for r in rows],  # every digit
                              ["ceiling", "loss", "digest", "same_bits_as_default"]))
    path = write_results("isa_digest", {"machine": machine, "recipe": args.recipe,
                                        "batch": args.batch, "rows": rows}, table)
    print(f"results: {path}")


if __name__ == "__main__":
    main()
