"""Model throughput against the machine's matmul limit: swin_t detector at 224 x 224.

Run (one command; about 10 minutes on the 2-core CPU)::

    JAX_PLATFORMS=cpu nice -n 5 /work/venv/bin/python benchmarks/bench_model.py

Measures, in one run: the float32 matmul rate (2048^2, jitted; before and after), the detector's
inference at batch 1 and 8 and its full train step (targets + loss + backward + SGD) at batch 8,
the Swin-T encoder alone (forward, and a train step on a toy loss) for the PyTorch comparison,
images/s as the median of repeated calls after warm-up, FLOPs from XLA's cost analysis of each
compiled function and the fraction of the matmul limit they reach; the train step's compile
time cold and warm through the persistent compilation cache (fresh processes); peak memory
(max RSS of a fresh process, and XLA's own buffer estimate) with and without rematerialisation
and for batch 64 by gradient accumulation; and the PyTorch reference (bench_torch.py) when a
torch interpreter is found (``--torch-python``, default /tmp/torchbench/bin/python).
Writes ``benchmarks/results/model.json`` and ``model.md``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path[:0] = [str(HERE), str(HERE.parent)]

from common import (  # noqa: E402
    compiled_flops,
    load_average,
    machine_info,
    markdown_table,
    measure_matmul_limit,
    peak_rss_of,
    time_interleaved,
    write_results,
)

TORCH_PYTHON = "/tmp/torchbench/bin/python"


# ------------------------------------------------------------------------------ builders


def model_config(name: str, remat: bool = False, dtype: str = "float32"):
    """The named detector config, with Swin-block rematerialisation when the model has it."""
    from graspformer_jax.configs import SwinConfig, detector_config

    names = {f.name for f in dataclasses.fields(SwinConfig)}
    cfg = detector_config(name)
    if remat:
        if "remat" not in names:
            raise SystemExit("this model has no SwinConfig.remat field: cannot remat")
        cfg = dataclasses.replace(cfg, encoder=dataclasses.replace(cfg.encoder, remat=True))
    return cfg


def synthetic_batch(batch: int, size: int, grasps: int = 16, seed: int = 0) -> dict:
    """An iterator-style batch of random images and 1..grasps random grasps per image."""
    import numpy as np

    rng = np.random.default_rng(seed)
    xy = rng.uniform(0.1 * size, 0.9 * size, (batch, grasps, 2))
    wh = rng.uniform(0.05 * size, 0.3 * size, (batch, grasps, 2))
    th = rng.uniform(-1.5, 1.5, (batch, grasps, 1))
    return {
        "image": rng.integers(0, 256, (batch, size, size, 3), dtype=np.uint8),
        "grasps": np.concatenate([xy, wh, th], -1).astype(np.float32),
        "count": rng.integers(1, grasps + 1, (batch,)).astype(np.int32),
        "classes": np.zeros((batch, grasps), np.int32),
        "valid": np.ones((batch,), bool),
    }


def detector_train(name: str, size: int, batch: int, micro: int = 1, remat: bool = False,
                   dtype: str = "float32"):
    """(jitted train step, state, batch, rng) for the paper's SGD recipe, optionally with
    ``micro`` accumulation micro-batches, remat, or a bf16 compute policy."""
    import jax

    from graspformer_jax.configs import ObjectiveConfig, get_recipe
    from graspformer_jax.models.detector import GraspDetector
    from graspformer_jax.training.optim import make_optimizer
    from graspformer_jax.training.state import create_train_state
    from graspformer_jax.training.step import make_train_step

    model = GraspDetector(dataclasses.replace(model_config(name, remat), dtype=dtype))
    paper_sgd = get_recipe("paper").optim
    tx = make_optimizer(paper_sgd, steps_per_epoch=100, total_steps=1000)
    step = make_train_step(model, tx, ObjectiveConfig(), microbatches=micro)
    state = jax.jit(lambda: create_train_state(model, tx, jax.random.PRNGKey(0), size))()
    jitted = jax.jit(step, donate_argnums=(0,))
    return jitted, state, synthetic_batch(batch, size), jax.random.PRNGKey(1)


# ------------------------------------------------------------------------------ measurements


def measure(what: str, batch: int, jitted, args: tuple, limit: float, repeats: int,
            warmup: int, carry_state: bool = False) -> dict:
    """Compile ``jitted(*args)``, read its FLOPs, time it; ``carry_state`` feeds the returned
    state back in (train steps donate their input state)."""

    start = time.perf_counter()
    compiled = jitted.lower(*args).compile()
    compile_s = time.perf_counter() - start
    flops = compiled_flops(compiled)
    memory = compiled.memory_analysis()
    holder = {"args": args}

    def call():
        out = compiled(*holder["args"])
        if carry_state:
            holder["args"] = (out[0], *holder["args"][1:])
        return out

    load = load_average()
    timing = time_interleaved(call, warmup=warmup, repeats=repeats)
    rate = flops / timing["median_s"] / 1e9
    row = {
        "what": what, "batch": batch, "median_s": timing["median_s"], "min_s": timing["min_s"],
        "images_per_s": batch / timing["median_s"], "gflop_per_call": flops / 1e9,
        "gflops": rate, "matmul_gflops": timing["matmul_gflops"],
        "fraction_of_matmul": rate / timing["matmul_gflops"],
        "fraction_of_best_matmul": rate / limit, "compile_s": compile_s,
        "xla_temp_mib": getattr(memory, "temp_size_in_bytes", 0) / 2**20,
        "load_average": load, "times_s": timing["times_s"],
    }
    print(f"{what:34s} b={batch:2d}  {row['images_per_s']:6.2f} img/s  {rate:6.1f} GFLOP/s "
          f"({100 * row['fraction_of_matmul']:.0f} % of the interleaved matmul's "
          f"{timing['matmul_gflops']:.0f})  load {load[0]}", flush=True)
    return row


def throughput_rows(args, limit: float) -> list[dict]:
    import jax
    import jax.numpy as jnp
    import numpy as np
    import optax

    from graspformer_jax.models.detector import GraspDetector
    from graspformer_jax.models.swin import SwinEncoder
    from graspformer_jax.training.state import init_params

    rows = []
    size = args.size
    model = GraspDetector(model_config(args.model))
    params = jax.jit(lambda: init_params(model, jax.random.PRNGKey(0), size))()
    forward = jax.jit(lambda p, x: model.apply({"params": p}, x))
    for batch in (1, 8):
        images = jnp.asarray(synthetic_batch(batch, size)["image"])
        rows.append(measure("detector forward", batch, forward, (params, images), limit,
                            args.repeats, args.warmup))
    step, state, batch, rng = detector_train(args.model, size, 8)
    rows.append(measure("detector train step (SGD)", 8, step, (state, batch, rng), limit,
                        args.repeats, args.warmup, carry_state=True))
    del state

    # The encoder alone, as the PyTorch reference computes it.
    encoder = SwinEncoder(model.config.encoder)
    images = jnp.asarray(np.random.default_rng(0).normal(size=(8, size, size, 3)), jnp.float32)
    enc_params = jax.jit(lambda: encoder.init(jax.random.PRNGKey(0), images[:1])["params"])()
    enc_forward = jax.jit(lambda p, x: encoder.apply({"params": p}, x))
    for b in (1, 8):
        rows.append(measure("encoder forward", b, enc_forward, (enc_params, images[:b]), limit,
                            args.repeats, args.warmup))
    tx = optax.sgd(1e-3, momentum=0.9)

    def enc_step(carry, x):
        p, opt = carry

        def loss_fn(p):
            return sum(jnp.mean(jnp.square(o)) for o in encoder.apply({"params": p}, x).values())

        grads = jax.grad(loss_fn)(p)
        updates, opt = tx.update(grads, opt, p)
        return (optax.apply_updates(p, updates), opt), None

    rows.append(measure("encoder train step (toy loss, SGD)", 8,
                        jax.jit(enc_step, donate_argnums=(0,)),
                        ((enc_params, tx.init(enc_params)), images), limit, args.repeats,
                        args.warmup, carry_state=True))
    if args.bf16:
        bf16_params = params
        from graspformer_jax.training.precision import mixed_precision_apply

        apply16 = mixed_precision_apply(model.apply, "bfloat16")
        fwd16 = jax.jit(lambda p, x: apply16({"params": p}, x))
        rows.append(measure("detector forward bf16", 8, fwd16,
                            (bf16_params, jnp.asarray(synthetic_batch(8, size)["image"])),
                            limit, args.repeats, args.warmup))
    return rows


# ------------------------------------------------------------------------------ subprocesses


def compile_probe(args) -> None:
    """(In a fresh process) time trace+lower and compile of the train step with the cache."""
    from graspformer_jax.training.loop import enable_compilation_cache

    enable_compilation_cache(args.cache_dir)
    start = time.perf_counter()
    step, state, batch, rng = detector_train(args.model, args.size, 8)
    build_s = time.perf_counter() - start
    start = time.perf_counter()
    lowered = step.lower(state, batch, rng)
    lower_s = time.perf_counter() - start
    start = time.perf_counter()
    lowered.compile()
    compile_s = time.perf_counter() - start
    print(json.dumps({"build_s": build_s, "lower_s": lower_s, "compile_s": compile_s}))


def memory_probe(args) -> None:
    """(In a fresh process) run one train step; print XLA's buffer estimate."""
    import jax

    step, state, batch, rng = detector_train(args.model, args.size, args.batch, args.micro,
                                             args.remat)
    compiled = step.lower(state, batch, rng).compile()
    memory = compiled.memory_analysis()
    if not args.compile_only:
        state, metrics = compiled(state, batch, rng)
        jax.block_until_ready(metrics)
    print(json.dumps({
        "xla_temp_mib": memory.temp_size_in_bytes / 2**20,
        "xla_argument_mib": memory.argument_size_in_bytes / 2**20,
        "xla_output_mib": memory.output_size_in_bytes / 2**20,
    }))


def self_command(*extra: str) -> list[str]:
    return [sys.executable, str(Path(__file__).resolve()), *extra]


def last_json_line(text: str) -> dict:
    for line in reversed(text.strip().splitlines()):
        if line.startswith("{"):
            return json.loads(line)
    raise RuntimeError(f"no JSON line in the probe's output: {text[-2000:]}")


def compile_rows(args) -> list[dict]:
    rows = []
    with tempfile.TemporaryDirectory(prefix="jaxcache_") as cache:
        for label in ("cold (empty cache)", "warm (cache filled by the cold run)"):
            start = time.perf_counter()
            proc = subprocess.run(
                self_command("--probe", "compile", "--cache-dir", cache, "--model", args.model,
                             "--size", str(args.size)),
                capture_output=True, text=True, check=True, timeout=900)
            wall = time.perf_counter() - start
            probe = last_json_line(proc.stdout)
            row = {"what": f"train step compile, {label}", "process_wall_s": wall, **probe,
                   "load_average": load_average()}
            print(f"{row['what']}: lower {probe['lower_s']:.1f} s, compile "
                  f"{probe['compile_s']:.1f} s, process {wall:.1f} s", flush=True)
            rows.append(row)
    return rows


def memory_rows(args) -> list[dict]:
    from graspformer_jax.configs import SwinConfig

    has_remat = "remat" in {f.name for f in dataclasses.fields(SwinConfig)}
    # (batch, micro-batches, remat, compile only): batch 64 in one piece is only compiled (XLA's
    # buffer estimate) so that the probe never takes the shared machine's memory.
    cases = [(8, 1, False, False), (64, 8, False, False), (64, 1, False, True)]
    if has_remat:
        cases += [(8, 1, True, False), (64, 8, True, False), (64, 1, True, True)]
    rows = []
    for batch, micro, remat, compile_only in cases:
        extra = ["--probe", "memory", "--batch", str(batch), "--micro", str(micro),
                 "--model", args.model, "--size", str(args.size)]
        extra += ["--remat"] if remat else []
        extra += ["--compile-only"] if compile_only else []
        result = peak_rss_of(self_command(*extra), timeout=1800)
        if result["returncode"] != 0:
            raise RuntimeError(f"memory probe {extra} failed: {result['stderr_tail']}")
        probe = last_json_line(result["stdout"])
        row = {"what": "train step memory", "batch": batch, "micro_batches": micro,
               "remat": remat, "ran": not compile_only,
               "max_rss_mib": None if compile_only else result["max_rss_mib"], **probe,
               "load_average": load_average()}
        print(f"memory b={batch} micro={micro} remat={remat} ran={not compile_only}: "
              f"RSS {row['max_rss_mib']} MiB, XLA temp {probe['xla_temp_mib']:.0f} MiB",
              flush=True)
        rows.append(row)
    return rows


def torch_rows(args, jax_rows: list[dict]) -> list[dict]:
    python = args.torch_python
    if not python or not Path(python).exists():
        print(f"PyTorch reference skipped: no interpreter at {python}", flush=True)
        return []
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "torch.json"
        subprocess.run([python, str(HERE / "bench_torch.py"), "--threads", str(os.cpu_count()),
                        "--size", str(args.size), "--repeats", str(args.repeats),
                        "--warmup", str(args.warmup), "--out", str(out)],
                       check=True, timeout=1800, capture_output=True)
        ref = json.loads(out.read_text())
    ours = {(r["what"].split(" (")[0], r["batch"]): r for r in jax_rows}
    rows = []
    for r in ref["rows"]:
        key = {"backbone forward": "encoder forward",
               "backbone train step": "encoder train step"}[r["what"]]
        mine = ours.get((key, r["batch"]))
        rows.append({"what": f"PyTorch {ref['torch']} {r['what']}", "batch": r["batch"],
                     "median_s": r["median_s"], "images_per_s": r["images_per_s"],
                     "threads": ref["threads"], "load_average": ref["load_average"],
                     "jax_speedup": None if mine is None
                     else mine["images_per_s"] / r["images_per_s"]})
        print(f"{rows[-1]['what']:34s} b={r['batch']:2d}  {r['images_per_s']:6.2f} img/s  "
              f"JAX/PyTorch {rows[-1]['jax_speedup']:.2f}x", flush=True)
    return rows


# ------------------------------------------------------------------------------ main


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="swin_t")
    parser.add_argument("--size", type=int, default=224)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--parts", nargs="+", default=["throughput", "compile", "memory", "torch"],
                        choices=["throughput", "compile", "memory", "torch"])
    parser.add_argument("--bf16", action="store_true", help="also time a bf16 forward")
    parser.add_argument("--torch-python", default=os.environ.get("TORCH_PYTHON", TORCH_PYTHON))
    parser.add_argument("--name", default="model", help="results file name")
    # internal: the fresh-process probes
    parser.add_argument("--probe", choices=["compile", "memory"], help=argparse.SUPPRESS)
    parser.add_argument("--cache-dir", help=argparse.SUPPRESS)
    parser.add_argument("--batch", type=int, default=8, help=argparse.SUPPRESS)
    parser.add_argument("--micro", type=int, default=1, help=argparse.SUPPRESS)
    parser.add_argument("--remat", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--compile-only", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.probe == "compile":
        return compile_probe(args)
    if args.probe == "memory":
        return memory_probe(args)

    payload = {"machine": machine_info(), "model": args.model, "size": args.size,
               "load_average_start": load_average()}
    limit_before = measure_matmul_limit()
    print(f"matmul limit {limit_before['gflops']:.1f} GFLOP/s (float32 2048^2)", flush=True)
    rows: list[dict] = []
    if "throughput" in args.parts:
        rows += throughput_rows(args, limit_before["best_gflops"])
    limit_after = measure_matmul_limit()
    print(f"matmul limit after: {limit_after['gflops']:.1f} GFLOP/s", flush=True)
    payload["matmul_before"], payload["matmul_after"] = limit_before, limit_after
    payload["throughput"] = rows
    save(args, payload)  # after each part, so that an interrupted run keeps what it measured
    if "torch" in args.parts:
        payload["torch"] = torch_rows(args, rows)
        save(args, payload)
    if "compile" in args.parts:
        payload["compile"] = compile_rows(args)
        save(args, payload)
    if "memory" in args.parts:
        payload["memory"] = memory_rows(args)
    payload["load_average_end"] = load_average()
    print(save(args, payload))


def save(args, payload: dict) -> str:
    """Write the results so far (JSON + Markdown table); returns the table."""
    machine, before, after = payload["machine"], payload["matmul_before"], payload["matmul_after"]
    table = (f"Machine: {machine.get('cpu_model', '?')}, {machine['cpu_count']} cores; "
             f"float32 matmul limit {before['gflops']:.0f} GFLOP/s before, "
             f"{after['gflops']:.0f} after; load average {payload['load_average_start']} at "
             "start. fraction_of_matmul is against the 2048^2 matmul timed alternately with "
             "the model (same load).\n\n")
    table += markdown_table(payload["throughput"] + payload.get("torch", []),
                            ["what", "batch", "images_per_s", "median_s", "gflop_per_call",
                             "gflops", "matmul_gflops", "fraction_of_matmul", "jax_speedup"])
    if payload.get("compile"):
        table += "\n" + markdown_table(payload["compile"],
                                       ["what", "lower_s", "compile_s", "process_wall_s"])
    if payload.get("memory"):
        table += "\n" + markdown_table(payload["memory"],
                                       ["batch", "micro_batches", "remat", "ran", "max_rss_mib",
                                        "xla_temp_mib"])
    write_results(args.name, payload, table)
    return table


if __name__ == "__main__":
    main()
