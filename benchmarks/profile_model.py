"""Where the time goes: an XLA profile of a compiled function, grouped by kind of operation.

Run::

    XLA_FLAGS=--xla_cpu_enable_xprof_traceme=true JAX_PLATFORMS=cpu nice -n 5 \\
        /work/venv/bin/python benchmarks/profile_model.py --what train

Traces a few calls with ``jax.profiler``, reads the per-thunk events back
(``jax.profiler.ProfileData``), maps each event to its instruction in the optimised HLO
(``compiled.as_text()``) and groups the time into: dot (matmuls and convolutions, with their
fused prologue/epilogue), GELU (erf), softmax-like (exp + reduce), other reductions (LayerNorm),
transposes/copies, gathers/scatters, other elementwise. For each dot fusion it also computes the
FLOPs from the HLO shapes and so its own GFLOP/s. Writes ``benchmarks/results/profile_<what>.json``
and ``.md``. Event durations are summed over the worker threads (CPU time, not wall time).
"""

from __future__ import annotations

import argparse
import collections
import glob
import math
import re
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path[:0] = [str(HERE), str(HERE.parent)]

from common import load_average, machine_info, markdown_table, write_results  # noqa: E402

INSTR = re.compile(r"^(?:ROOT )?%?([\w.\-]+) = (\S+) ([\w\-]+)\((.*)$")
SHAPE = re.compile(r"[a-z0-9]+\[([\d,]*)\]")


def parse_hlo(text: str) -> tuple[dict, dict]:
    """(computations: name -> instruction lines, instructions: name -> (opcode, shape, line))."""
    comps: dict[str, list[str]] = {}
    current = None
    for line in text.splitlines():
        head = re.match(r"^(?:ENTRY )?%?([\w.\-]+) .*\{$", line)
        if head and ("->" in line or line.startswith("ENTRY")):
            current = head.group(1)
            comps[current] = []
        elif current and " = " in line:
            comps[current].append(line.strip())
    instrs = {}
    for lines in comps.values():
        for line in lines:
            m = INSTR.match(line)
            if m:
                instrs[m.group(1)] = (m.group(3), m.group(2), line)
    return comps, instrs


def called(line: str) -> list[str]:
    return re.findall(r"(?:calls|to_apply)=%?([\w.\-]+)", line)


def body_lines(comps: dict, line: str) -> list[str]:
    """All instruction lines reachable from ``line`` through called computations."""
    out, todo, seen = [line], called(line), set()
    while todo:
        comp = todo.pop()
        if comp in seen:
            continue
        seen.add(comp)
        for inner in comps.get(comp, []):
            out.append(inner)
            todo += called(inner)
    return out


def dims(shape_text: str) -> list[int]:
    m = SHAPE.search(shape_text)
    return [int(d) for d in m.group(1).split(",") if d] if m else []


def dot_flops(lines: list[str], instrs: dict) -> tuple[float, str]:
    """(2 * output elements * contracted size summed over the dots in ``lines``, the first
    dot's source op name)."""
    total, where = 0.0, ""
    for line in lines:
        m = INSTR.match(line)
        if not m or m.group(3) not in ("dot", "convolution"):
            continue
        out = math.prod(dims(m.group(2)))
        operands = re.findall(r"%([\w.\-]+)", m.group(4).split(")")[0])
        shapes = [dims(instrs[o][1]) if o in instrs else [] for o in operands[:2]]
        if m.group(3) == "dot":
            contract = re.search(r"lhs_contracting_dims=\{([\d,]*)\}", line)
            lhs = shapes[0] if shapes else []
            k = math.prod(lhs[int(i)] for i in contract.group(1).split(",") if i) \
                if contract and lhs else 0
        else:  # convolution: kernel spatial size x input channels (all but the rhs's last dim)
            rhs = shapes[1] if len(shapes) > 1 else []
            k = math.prod(rhs[:-1]) if rhs else 0
        total += 2.0 * out * k
        name = re.search(r'op_name="([^"]+)"', line)
        if name and not where:
            where = "/".join(name.group(1).split("/")[2:-1])
    return total, where


def classify(ops: set[str]) -> str:
    if ops & {"dot", "convolution"}:
        return "dot (+ fused prologue/epilogue)"
    if "erf" in ops:
        return "GELU (erf)"
    if "exponential" in ops and "reduce" in ops:
        return "softmax-like (exp + reduce)"
    if "reduce" in ops:
        return "other reductions (LayerNorm, sums)"
    if ops & {"gather", "scatter", "dynamic-slice", "dynamic-update-slice"}:
        return "gather/scatter/dynamic-slice"
    if ops & {"transpose", "copy"}:
        return "transpose/copy"
    if ops & {"concatenate", "slice", "pad", "reverse"}:
        return "concatenate/slice/pad"
    return "other elementwise"


def build(what: str, model_name: str, size: int, batch: int):
    import jax
    import jax.numpy as jnp
    from bench_model import detector_train, model_config, synthetic_batch

    from graspformer_jax.models.detector import GraspDetector
    from graspformer_jax.models.swin import SwinEncoder
    from graspformer_jax.training.state import init_params

    if what == "train":
        step, state, data, rng = detector_train(model_name, size, batch)
        return step, (state, data, rng), True
    if what == "encoder":
        encoder = SwinEncoder(model_config(model_name).encoder)
        x = jnp.zeros((batch, size, size, 3))
        params = jax.jit(lambda: encoder.init(jax.random.PRNGKey(0), x[:1]))()
        return jax.jit(lambda p, x: encoder.apply(p, x)), (params, x), False
    model = GraspDetector(model_config(model_name))
    params = jax.jit(lambda: init_params(model, jax.random.PRNGKey(0), size))()
    images = jnp.asarray(synthetic_batch(batch, size)["image"])
    return jax.jit(lambda p, x: model.apply({"params": p}, x)), (params, images), False


def main(argv=None) -> None:
    import jax

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--what", choices=["forward", "encoder", "train"], default="forward")
    parser.add_argument("--model", default="swin_t")
    parser.add_argument("--size", type=int, default=224)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--calls", type=int, default=3)
    parser.add_argument("--top", type=int, default=15)
    args = parser.parse_args(argv)

    fn, call_args, carry = build(args.what, args.model, args.size, args.batch)
    compiled = fn.lower(*call_args).compile()
    comps, instrs = parse_hlo(compiled.as_text())
    holder = {"args": call_args}

    def call():
        out = compiled(*holder["args"])
        if carry:
            holder["args"] = (out[0], *holder["args"][1:])
        return jax.block_until_ready(out)

    for _ in range(2):
        call()
    load = load_average()
    with tempfile.TemporaryDirectory() as trace_dir:
        start = time.perf_counter()
        with jax.profiler.trace(trace_dir):
            for _ in range(args.calls):
                call()
        wall = (time.perf_counter() - start) / args.calls
        files = glob.glob(f"{trace_dir}/**/*.xplane.pb", recursive=True)
        profile = jax.profiler.ProfileData.from_file(files[0])
        per_event = collections.Counter()
        for plane in profile.planes:
            for line in plane.lines:
                for event in line.events:
                    if event.name in instrs:
                        per_event[event.name] += event.duration_ns / args.calls / 1e6
    if not per_event:
        raise SystemExit("no XLA op events in the trace: set "
                         "XLA_FLAGS=--xla_cpu_enable_xprof_traceme=true")
    groups = collections.Counter()
    dots = []
    for name, ms in per_event.items():
        lines = body_lines(comps, instrs[name][2])
        ops = {m.group(3) for m in map(INSTR.match, lines) if m}
        kind = classify(ops)
        groups[kind] += ms
        if kind.startswith("dot"):
            flops, where = dot_flops(lines, instrs)
            dots.append({"fusion": name, "op": where, "shape": instrs[name][1].split("{")[0],
                         "cpu_ms": ms,
                         "gflop": flops / 1e9, "gflops_per_cpu_s": flops / ms / 1e6,
                         "fused_ops": ",".join(sorted(ops - {"parameter", "fusion", "dot",
                                                              "bitcast", "constant"}))[:80]})
    total = sum(groups.values())
    group_rows = [{"kind": k, "cpu_ms": v, "share": v / total} for k, v in groups.most_common()]
    dots.sort(key=lambda d: -d["cpu_ms"])
    dot_total = sum(d["gflop"] for d in dots)
    dot_ms = sum(d["cpu_ms"] for d in dots)
    summary = {"wall_ms_per_call": wall * 1e3, "op_cpu_ms_per_call": total,
               "dot_gflop": dot_total, "dot_gflops_per_cpu_s": dot_total / dot_ms * 1e3,
               "load_average": load}
    print(summary)
    table = (f"{args.what}, {args.model} {args.size}px batch {args.batch}: wall "
             f"{wall * 1e3:.0f} ms/call, op CPU time {total:.0f} ms/call, dots "
             f"{dot_total:.1f} GFLOP at {summary['dot_gflops_per_cpu_s']:.0f} GFLOP/s per "
             f"CPU-second (load {load[0]}).\n\n")
    table += markdown_table(group_rows, ["kind", "cpu_ms", "share"]) + "\n"
    table += markdown_table(dots[:args.top], ["fusion", "op", "shape", "cpu_ms", "gflop",
                                              "gflops_per_cpu_s", "fused_ops"])
    print(table)
    write_results(f"profile_{args.what}", {"machine": machine_info(), "args": vars(args),
                                           "summary": summary, "groups": group_rows,
                                           "dots": dots}, table)


if __name__ == "__main__":
    main()
