"""Swin-T in JAX against timm in the same run, alternately; compile time; peak memory.

One command (9 minutes on the quiet 2-core CPU with one ``--variant``; benchmarks/README.md
gives the exact one behind the reported numbers)::

    JAX_PLATFORMS=cpu nice -n 5 /work/venv/bin/python benchmarks/bench_model.py

Parts (``--parts``, default ``alternate compile``; ``memory`` on request, it starts six more
processes):

* ``alternate``: starts one JAX worker (``jax_cases.py``) and the timm workers
  (``bench_torch.py`` in the torch venv ``--torch-python``: eager, and ``torch.compile`` unless
  ``--no-compile``) as separate processes, sets every case up (compile + warm-up), then takes
  ``--rounds`` rounds: in each round every case is timed once on every worker that has it, the
  workers' order rotating from round to round, so that both frameworks see the same load.
  Cases: the 2048^2 float32 matmul (the limit, timed in every round), the Swin-T encoder forward
  at batch 1 and 8 and its train step at batch 8 (toy loss, SGD momentum; the cases timm also
  runs), the whole swin_t detector forward and train step at batch 8, and the CPU recipe's
  train step (swin_cpu, window 5, 160 px). Per row: median seconds, images/s, model GFLOP/s
  (dot/conv FLOPs of the JAX jaxpr, see ``jax_cases.py``), the fraction of the matmul rate of
  the same rounds, and the speedup against timm (median over rounds of the per-round ratio).
  ``--variant LABEL,TREE,XLA_FLAGS`` adds JAX workers running another tree (e.g. an older
  commit unpacked with ``git archive``) or other XLA flags, for A/B measurements in one run.
* ``compile``: the swin_t train step's trace + lower and compile time in fresh processes, cold
  (empty persistent cache) and warm (the cache that the cold run filled).
* ``memory``: max RSS of a fresh process running one swin_t train step, and XLA's buffer
  estimate, with and without remat and for batch 64 by gradient accumulation.

Writes ``benchmarks/results/<--name>.json`` and ``.md`` (default ``model``) after each part.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path[:0] = [str(HERE), os.environ.get("BENCH_TREE", str(HERE.parent))]

from alternate import Worker, thread_env  # noqa: E402
from common import (  # noqa: E402
    load_average,
    machine_info,
    markdown_table,
    peak_rss_of,
    write_results,
)

TORCH_PYTHON = "/work/venv-torch/bin/python"
REFERENCE = "timm"
# case -> (batch, which workers run it, calls per turn)
CASES = {
    "matmul_2048": (None, ("jax",), 3),
    "encoder_forward_b1": (1, ("jax", "timm"), 3),
    "encoder_forward_b8": (8, ("jax", "timm"), 1),
    "encoder_train_b8": (8, ("jax", "timm"), 1),
    "detector_forward_b8": (8, ("jax",), 1),
    "detector_train_b8": (8, ("jax",), 1),
    "cpu_train_b8": (8, ("jax",), 2),
}


# ------------------------------------------------------------------------------ builders


def model_config(name, remat: bool = False, dtype: str = "float32"):
    """The named detector config (or a DetectorConfig itself), with Swin-block
    rematerialisation when the model has it."""
    from graspformer_jax.configs import SwinConfig, detector_config

    names = {f.name for f in dataclasses.fields(SwinConfig)}
    cfg = detector_config(name) if isinstance(name, str) else name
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
    from graspformer_jax.training.optim import optimizer_at
    from graspformer_jax.training.state import create_train_state
    from graspformer_jax.training.step import make_train_step

    model = GraspDetector(dataclasses.replace(model_config(name, remat), dtype=dtype))
    paper_sgd = get_recipe("paper").optim
    optimizer = optimizer_at(paper_sgd)
    step = make_train_step(model, optimizer, ObjectiveConfig(), microbatches=micro)
    state = jax.jit(lambda: create_train_state(model, optimizer(0.0), jax.random.PRNGKey(0),
                                               size))()
    # The peak learning rate, a constant here (the loop feeds each step's as an input).
    jitted = jax.jit(lambda st, b, r: step(st, b, r, paper_sgd.lr), donate_argnums=(0,))
    return jitted, state, synthetic_batch(batch, size), jax.random.PRNGKey(1)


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


# ------------------------------------------------------------------------------ alternating


def start_workers(args) -> list[tuple[str, str, Worker]]:
    """(label, kind, worker) for the JAX side, its variants and the timm side(s)."""
    env = {**thread_env(args.threads), "JAX_PLATFORMS": "cpu"}
    logs = Path(args.log_dir)
    logs.mkdir(parents=True, exist_ok=True)
    jax_cmd = [sys.executable, str(HERE / "jax_cases.py"), "--serve"]
    workers = [("jax", "jax", Worker("jax", jax_cmd, env, str(logs / "jax.log")))]
    for label, tree, flags, *more in args.variant or []:
        extra = {"BENCH_TREE": str(Path(tree).resolve()), "XLA_FLAGS": flags,
                 **dict(item.split("=", 1) for item in more)}
        workers.append((label, "jax", Worker(label, jax_cmd, {**env, **extra},
                                             str(logs / f"{label}.log"))))
    if args.torch_python and Path(args.torch_python).exists():
        torch_cmd = [args.torch_python, str(HERE / "bench_torch.py"), "--serve",
                     "--threads", str(args.threads)]
        workers.append(("timm", "timm", Worker("timm", torch_cmd, env, str(logs / "timm.log"))))
        for label, assignments in args.timm_variant or []:
            extra = dict(item.split("=", 1) for item in assignments.split(";") if item)
            workers.append((label, "timm", Worker(label, torch_cmd, {**env, **extra},
                                                  str(logs / f"{label}.log"))))
        if not args.no_compile:
            workers.append(("timm+compile", "timm",
                            Worker("timm+compile", torch_cmd + ["--compile"], env,
                                   str(logs / "timm_compile.log"))))
    else:
        print(f"timm skipped: no torch interpreter at {args.torch_python}", flush=True)
    return workers


def setup_cases(workers, cases: list[str], variant_cases: list[str] | None = None) -> dict:
    """Set every case up on every worker that runs it (variants: only ``variant_cases`` if
    given, plus the matmul); ``{(label, case): meta or error}``."""
    ready = {}
    main_labels = {"jax", REFERENCE, "timm+compile"}
    for case in cases:
        for label, kind, worker in workers:
            if kind not in CASES[case][1]:
                continue
            if (variant_cases and label not in main_labels and case not in variant_cases
                    and not case.startswith("matmul")):
                continue
            reply = worker.ask(cmd="setup", case=case)
            ready[(label, case)] = reply
            status = (f"compile {reply.get('compile_s', 0):.1f} s, setup {reply['setup_s']:.1f} s"
                      if reply["ok"] else f"FAILED: {reply['error'][:200]}")
            print(f"setup {label:14s} {case:20s} {status}", flush=True)
    return ready


def alternate_rounds(workers, ready: dict, cases: list[str], rounds: int, gap_s: float) -> dict:
    """``{(label, case): [per-round seconds]}``; a turn's time is the median of its calls
    (the best of them for the matmul). Also returns per-round load averages."""
    times = {key: [] for key, meta in ready.items() if meta["ok"]}
    cpu = {key: [] for key in times}
    loads = []
    for r in range(rounds):
        loads.append(load_average())
        for case in cases:
            turn = [(label, w) for label, _, w in workers if (label, case) in times]
            shift = r % len(turn) if turn else 0
            for label, worker in turn[shift:] + turn[:shift]:
                time.sleep(gap_s)
                reply = worker.ask(cmd="time", case=case, calls=CASES[case][2])
                calls = reply["times_s"]
                pick = min if case.startswith("matmul") else statistics.median
                times[(label, case)].append(pick(calls))
                cpu[(label, case)].append(pick(reply["cpu_s"]))
        print(f"round {r + 1}/{rounds} done, load {loads[-1]}", flush=True)
    return {"times": times, "cpu": cpu, "loads": loads}


def summarise(ready: dict, timed: dict, baseline_label: str = "jax") -> list[dict]:
    """Rows per (label, case): median s, images/s, GFLOP/s, fraction of the same rounds' matmul
    rate, the speedup against timm as the median of the per-round ratios, and for JAX variants
    the wall and CPU-time speedups against the main JAX worker."""
    times = timed["times"]
    matmul = times.get(("jax", "matmul_2048"))
    mm_flops = ready[("jax", "matmul_2048")]["model_gflop"] if matmul else None
    mm_rate = statistics.median(mm_flops / t for t in matmul) if matmul else None
    rows = []
    for (label, case), ts in times.items():
        batch = CASES[case][0]
        flops = (ready.get(("jax", case)) or {}).get("model_gflop")
        med = statistics.median(ts)
        row = {"case": case, "label": label, "batch": batch, "median_s": med, "min_s": min(ts),
               "images_per_s": batch / med if batch else None, "model_gflop": flops,
               "gflops": flops / med if flops else None,
               "compile_s": ready[(label, case)].get("compile_s"),
               "setup_s": ready[(label, case)].get("setup_s"), "times_s": ts,
               "cpu_s": timed["cpu"][(label, case)],
               "median_cpu_s": statistics.median(timed["cpu"][(label, case)])}
        row["fraction_of_matmul"] = row["gflops"] / mm_rate if flops and mm_rate else None
        ref = times.get((REFERENCE, case))
        if ref and label != REFERENCE:
            row["speedup_vs_timm"] = statistics.median(
                a / b for a, b in zip(ref, ts, strict=False))
        first = times.get((baseline_label, case))
        if first and label != baseline_label:  # JAX variants against the main JAX worker
            row["speedup_vs_jax"] = statistics.median(a / b for a, b in zip(first, ts,
                                                                             strict=False))
            row["cpu_speedup_vs_jax"] = statistics.median(
                a / b for a, b in zip(timed["cpu"][(baseline_label, case)],
                                      timed["cpu"][(label, case)], strict=False))
        rows.append(row)
    return rows


def per_round_ratio(slow: dict | None, fast: dict | None) -> float | None:
    """How many times faster ``fast`` is than ``slow`` (two summarised rows of one case): the
    median over rounds of the per-round ratio of their seconds."""
    if not slow or not fast:
        return None
    return statistics.median(a / b for a, b in zip(slow["times_s"], fast["times_s"],
                                                     strict=False))


def headline(rows: list[dict]) -> tuple[list[dict], list[str]]:
    """The JAX/timm table: per case, JAX's images/s and fraction of the matmul, each timm
    worker's images/s and fraction, JAX's speedup against each timm worker and against each
    JAX variant (medians of per-round ratios). Returns (rows, columns)."""
    by = {(r["label"], r["case"]): r for r in rows}
    labels = list(dict.fromkeys(r["label"] for r in rows))
    refs = [label for label in labels if label.startswith(REFERENCE)]
    variants = [label for label in labels if label != "jax" and label not in refs]
    table, columns = [], ["case", "batch", "jax images/s", "jax fraction of matmul"]
    for case in CASES:
        mine = by.get(("jax", case))
        if case.startswith("matmul") or not mine:
            continue
        row = {"case": case, "batch": CASES[case][0], "jax images/s": mine["images_per_s"],
               "jax fraction of matmul": mine["fraction_of_matmul"]}
        for ref in refs:
            other = by.get((ref, case))
            row[f"{ref} images/s"] = other and other["images_per_s"]
            row[f"{ref} fraction of matmul"] = other and other["fraction_of_matmul"]
            row[f"jax / {ref}"] = per_round_ratio(other, mine)
        for label in variants:
            row[f"jax / {label}"] = per_round_ratio(by.get((label, case)), mine)
        table.append(row)
        columns += [key for key in row if key not in columns]
    return table, columns


def alternate_part(args) -> dict:
    cases = [c for c in CASES if c in args.cases]
    if "matmul_2048" not in cases:
        cases.insert(0, "matmul_2048")
    workers = start_workers(args)
    try:
        infos = {label: w.ask(cmd="info") for label, _, w in workers}
        ready = setup_cases(workers, cases, args.variant_cases)
        timed = alternate_rounds(workers, ready, cases, args.rounds, args.gap)
    finally:
        for _, _, w in workers:
            w.close()
    rows = summarise(ready, timed)
    for row in rows:
        speed = row.get("speedup_vs_timm")
        print(f"{row['label']:14s} {row['case']:20s} {row['median_s']:8.3f} s  "
              + (f"{row['images_per_s']:6.2f} img/s  " if row["images_per_s"] else "")
              + (f"{row['fraction_of_matmul']:.2f} of matmul  " if row["fraction_of_matmul"]
                 else "") + (f"{speed:.2f}x timm" if speed else ""), flush=True)
    failed = {f"{k[0]}/{k[1]}": v["error"] for k, v in ready.items() if not v["ok"]}
    return {"workers": infos, "rounds": args.rounds, "gap_s": args.gap, "rows": rows,
            "round_loads": timed["loads"], "failed": failed}


# ------------------------------------------------------------------------------ main


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--parts", nargs="+", default=["alternate", "compile"],
                        choices=["alternate", "compile", "memory"])
    parser.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--gap", type=float, default=0.3,
                        help="seconds of pause before each turn (spinning threads settle)")
    parser.add_argument("--threads", type=int, default=os.cpu_count())
    parser.add_argument("--torch-python", default=os.environ.get("TORCH_PYTHON", TORCH_PYTHON))
    parser.add_argument("--no-compile", action="store_true", help="no torch.compile row")
    parser.add_argument("--variant", action="append", metavar="LABEL,TREE,XLA_FLAGS",
                        type=lambda text: tuple(text.split(",", 2)[:2] + text.split(",", 2)[2]
                                                .split(";")),
                        help="another JAX worker: its label, project tree and XLA_FLAGS, then "
                        "optional ;VAR=VALUE environment settings")
    parser.add_argument("--timm-variant", action="append", metavar="LABEL,VAR=VALUE;...",
                        type=lambda text: tuple(text.split(",", 1)),
                        help="another timm worker with extra environment settings")
    parser.add_argument("--variant-cases", nargs="+", choices=list(CASES),
                        help="the cases the --variant / --timm-variant workers run (default all)")
    parser.add_argument("--log-dir", default=str(HERE.parent / "runs" / "bench_logs"))
    parser.add_argument("--model", default="swin_t")
    parser.add_argument("--size", type=int, default=224)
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
    if "alternate" in args.parts:
        payload["alternate"] = alternate_part(args)
        save(args, payload)  # after each part, so that an interrupted run keeps what it measured
    if "compile" in args.parts:
        payload["compile"] = compile_rows(args)
        save(args, payload)
    if "memory" in args.parts:
        payload["memory"] = memory_rows(args)
    payload["load_average_end"] = load_average()
    print(save(args, payload))


def save(args, payload: dict) -> str:
    """Write the results so far (JSON + Markdown tables); returns the tables."""
    machine = payload["machine"]
    table = (f"Machine: {machine.get('cpu_model', '?')}, {machine['cpu_count']} cores; load "
             f"average {payload['load_average_start']} at start.\n\n")
    alt = payload.get("alternate")
    if alt:
        loads = [x[0] for x in alt["round_loads"]]
        table += (f"Alternating rounds: {alt['rounds']} (1-min load {min(loads)}-{max(loads)}); "
                  "fraction_of_matmul is against the 2048^2 float32 matmul timed in the same "
                  "rounds; speedup_vs_timm is the median of per-round ratios.\n\n")
        table += ("JAX against timm (eager and torch.compile) and the JAX variants; a ratio > 1 "
                  "means JAX is faster:\n\n" + markdown_table(*headline(alt["rows"])) + "\n"
                  "Every worker's rows:\n\n")
        table += markdown_table(alt["rows"], ["case", "label", "batch", "images_per_s",
                                              "median_s", "model_gflop", "gflops",
                                              "fraction_of_matmul", "speedup_vs_timm",
                                              "median_cpu_s", "cpu_speedup_vs_jax",
                                              "compile_s"])
        for what, error in alt["failed"].items():
            table += f"\n{what} failed: {error[:300]}\n"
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
