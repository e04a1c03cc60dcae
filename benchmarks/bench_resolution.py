"""Train-step cost of the CPU recipe at 160 px (window 5) and 224 px (window 7), timed
alternately in one process so that both see the same load on a shared machine.

    JAX_PLATFORMS=cpu nice -n 5 /work/venv/bin/python benchmarks/bench_resolution.py

The recipe's train step (``cornell_sample_cpu``: swin_cpu, batch 8, targets + loss + backward +
AdamW) on synthetic batches of Cornell-like grasps; per round 5 steps at each size, median over
rounds; the projection to the recipe's 1,800 steps is the step time alone (no data loading,
validation or compile). Writes ``benchmarks/results/resolution.json`` and ``resolution.md``.

``--also-model swin_t`` adds a third case timed in the same alternation: that named model at
224 px with window 7, the geometry of the ImageNet Swin checkpoints ``experiments.import_swin``
reads, with the recipe's batch and objective; results then go to ``resolution_<model>.*``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path[:0] = [str(HERE), str(HERE.parent)]

from common import RESULTS_DIR, load_average, machine_info, markdown_table, write_atomic  # noqa: E402

SETTINGS = {160: ["data.image_size=160", "model.encoder.window_size=5"],
            224: ["data.image_size=224", "model.encoder.window_size=7"]}


def make_step(size: int, overrides: list[str]):
    """(jitted train step, state, batch) of the recipe at ``size`` px (window 5 at 160 and 7
    at 224), with ``overrides`` applied after the size's."""
    import jax
    import numpy as np

    from graspformer_jax import configs as C
    from graspformer_jax.models.detector import GraspDetector
    from graspformer_jax.training.optim import optimizer_at
    from graspformer_jax.training.state import create_train_state
    from graspformer_jax.training.step import make_train_step

    cfg = C.build_config("cornell_sample_cpu", [*SETTINGS[size], *overrides])
    model = GraspDetector(cfg.model)
    optimizer = optimizer_at(cfg.optim)
    state = jax.jit(lambda k: create_train_state(model, optimizer(0.0), k, size))(
        jax.random.key(0))
    rng = np.random.default_rng(0)
    b, g = cfg.data.batch_size, 30
    scale = size / 160
    grasps = np.stack([rng.uniform(40, 120, (b, g)) * scale, rng.uniform(40, 120, (b, g)) * scale,
                       rng.uniform(10, 35, (b, g)) * scale, rng.uniform(6, 16, (b, g)) * scale,
                       rng.uniform(-1.5, 1.5, (b, g))], -1).astype(np.float32)
    batch = {"image": rng.integers(0, 255, (b, size, size, 3), dtype=np.uint8),
             "grasps": grasps, "count": np.full((b,), g, np.int32),
             "classes": np.zeros((b, g), np.int32), "valid": np.ones((b,), bool)}
    step = make_train_step(model, optimizer, cfg.objective)  # at the peak learning rate
    return jax.jit(lambda st, b, r: step(st, b, r, cfg.optim.lr), donate_argnums=(0,)), state, batch


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rounds", type=int, default=6)
    p.add_argument("--steps", type=int, default=5, help="steps per size per round")
    p.add_argument("--set", dest="overrides", action="append", default=[])
    p.add_argument("--also-model", default=None,
                   help="also time this named model (e.g. swin_t) at 224 px, window 7")
    args = p.parse_args(argv)
    import jax

    load_before = load_average()
    cases = [("swin_cpu", size, args.overrides) for size in SETTINGS]
    if args.also_model:
        cases.append((args.also_model, 224, [f"model={args.also_model}", *args.overrides]))
    runs = {}
    for model, size, overrides in cases:
        step, state, batch = make_step(size, overrides)
        t0 = time.perf_counter()
        state, _ = step(state, batch, jax.random.key(1))
        jax.block_until_ready(state)
        runs[(model, size)] = {"step": step, "state": state, "batch": batch, "times": [],
                               "compile_and_first_s": time.perf_counter() - t0}
    for _ in range(args.rounds):
        for r in runs.values():
            for _ in range(args.steps):
                t0 = time.perf_counter()
                r["state"], m = r["step"](r["state"], r["batch"], jax.random.key(2))
                jax.block_until_ready(m["loss"])
                r["times"].append(time.perf_counter() - t0)
    rows = []
    for (model, size), r in runs.items():
        med = statistics.median(r["times"])
        rows.append({"model": model, "size": size, "window": 5 if size == 160 else 7,
                     "step_s": med, "images_per_s": 8 / med,
                     "projected_1800_steps_min": 1800 * med / 60,
                     "compile_and_first_s": r["compile_and_first_s"]})
    for row in rows[1:]:
        row["ratio_to_160"] = row["step_s"] / rows[0]["step_s"]
    result = {"benchmark": "resolution", "machine": machine_info(), "overrides": args.overrides,
              "load_average_before": load_before, "load_average_after": load_average(),
              "rounds": args.rounds, "steps_per_round": args.steps, "rows": rows}
    RESULTS_DIR.mkdir(parents=True, exist_ok=True)
    stem = f"resolution_{args.also_model}" if args.also_model else "resolution"
    write_atomic(RESULTS_DIR / f"{stem}.json", json.dumps(result, indent=2) + "\n")
    table = markdown_table(rows, ["model", "size", "window", "step_s", "images_per_s",
                                  "projected_1800_steps_min", "ratio_to_160"])
    write_atomic(RESULTS_DIR / f"{stem}.md",
                 f"# Recipe train step at 160 vs 224 px\n\nLoad average before/after: "
                 f"{load_before} / {result['load_average_after']} (2 cores).\n\n{table}")
    print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
