"""Where the time goes: XLA's per-op profile of a compiled case, beside timm's torch.profiler.

Run::

    XLA_FLAGS=--xla_cpu_enable_xprof_traceme=true JAX_PLATFORMS=cpu nice -n 5 \\
        /work/venv/bin/python benchmarks/profile_model.py --what encoder_train_b8

Compiles a case of ``jax_cases.py`` (default: the Swin-T encoder train step at batch 8, the
case timm also runs), traces a few calls with ``jax.profiler``, reads the per-thunk events back
(``jax.profiler.ProfileData``), maps each event to its instruction in the optimised HLO
(``compiled.as_text()``) and groups the time two ways: by what it computes in Swin terms and
direction (forward / backward / optimiser update: attention dots, dense layers, the
relative-position-bias gather and its scatter-add, window partition copies, the cyclic shift,
LayerNorm, GELU, softmax, drop path; from the JAX source path in each op's metadata), and by
kind of op. Every dot fusion also gets its FLOPs from the HLO shapes and its own GFLOP/s. For
``encoder_train_b8`` it then runs timm's eager train step of the same case under
``torch.profiler`` (``bench_torch.py --profile``) and groups its aten ops the same way.
Writes ``benchmarks/results/profile_<what>.json`` and ``.md``. XLA event durations are summed
over the worker threads (CPU time); torch's self times are the calling thread's (wall-like):
compare the shares, and each side's wall time per call.
"""

from __future__ import annotations

import argparse
import collections
import glob
import json
import math
import re
import subprocess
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
    """Coarse kind of a fused op from its opcodes."""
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


def op_names(lines: list[str]) -> list[str]:
    return re.findall(r'op_name="([^"]+)"', "\n".join(lines))


def direction_of(names: list[str]) -> str:
    """forward / backward (JAX's transpose of the forward) / update (outside the model)."""
    inside = [n for n in names if re.search(r"(Encoder|Detector|Swin|Fusion|Head)", n)]
    if not inside:
        return "update"
    return "backward" if any("transpose(" in n for n in inside) else "forward"


def part_of(ops: set[str], names: list[str]) -> str:
    """What a fused op computes, from its opcodes and the JAX module path of its source ops
    (``layers_i/blocks_j/attn/...``), in the terms of Swin: attention dots, dense layers,
    bias gather/scatter, window partition transposes, cyclic shift, LayerNorm, GELU, ..."""
    text = " ".join(names)
    if not re.search(r"(Encoder|Detector|Swin|Fusion|Head)", text):
        return "optimiser update, loss and targets"
    if ops & {"dot", "convolution"}:
        if re.search(r"attn/(qkv|proj)", text):
            return "dense: qkv + proj"
        if "/attn/" in text:
            return "attention dots (QK^T, AV)"
        if "/mlp/" in text:
            return "dense: MLP fc1 + fc2"
        if re.search(r"downsample|patch_embed", text):
            return "patch embed / merging"
        return "decoder / head convolutions and dots"
    if ops & {"gather", "scatter"}:
        return "bias gather / scatter-add" if "/attn/" in text else "other gather/scatter"
    if "_roll_static" in text or "roll" in text:
        return "cyclic shift (roll)"
    if "DropPath" in text:
        return "drop path (RNG, mask)"
    if "/mlp/" in text:
        return "GELU"
    if "/attn/" in text:
        if "exponential" in ops:
            return "softmax (+ bias, mask)"
        if ops & {"transpose", "copy"}:
            return "attention head split / merge copies"
        return "attention other (bias, mask, scale)"
    if re.search(r"norm\d?/|norm/", text):
        return "LayerNorm"
    if ops & {"transpose", "copy"}:
        return "window partition / reverse copies"
    if ops & {"concatenate", "slice", "pad"}:
        return "pad / slice / concatenate"
    return "other elementwise (residual adds, ...)"


TORCH_PARTS = (  # (regex on the aten op name, part); first match wins
    (r"scaled_dot_product|_flash_attention|bmm|baddbmm|softmax", "attention dots (QK^T, AV)"),
    (r"addmm|^aten::mm$|^aten::linear$|matmul", "dense: qkv + proj + MLP"),
    (r"convolution|conv2d", "patch embed / merging"),
    (r"layer_norm", "LayerNorm"),
    (r"gelu", "GELU"),
    (r"index_put|^aten::index$|index_select|gather|scatter", "bias gather / scatter-add"),
    (r"roll", "cyclic shift (roll)"),
    (r"copy_|clone|contiguous|permute|cat$|_to_copy", "copies (window partition, heads, cat)"),
    (r"bernoulli|div_|drop", "drop path"),
    (r"^aten::(add|mul|add_|mul_|sum|mean|pow|square|fill_|empty|ones_like)", "elementwise, "
     "residuals, loss"),
)


def torch_part(op: str) -> str:
    for pattern, part in TORCH_PARTS:
        if re.search(pattern, op):
            return part
    return "other"


def torch_profile(python: str, calls: int) -> dict | None:
    """timm's eager train step under torch.profiler (bench_torch.py --profile), grouped."""
    if not python or not Path(python).exists():
        print(f"timm profile skipped: no torch interpreter at {python}", flush=True)
        return None
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "torch_profile.json"
        subprocess.run([python, str(HERE / "bench_torch.py"), "--profile", str(out),
                        "--calls", str(calls)], check=True, timeout=1800)
        result = json.loads(out.read_text())
    # self CPU time of every aten op, by phase (forward / backward / update) and Swin part
    parts = collections.Counter()
    for row in result["ops"]:
        part = ("optimiser update" if row["direction"] == "update" else torch_part(row["op"]))
        parts[(row["direction"], part)] += row["self_cpu_ms"]
    total = sum(parts.values())
    result["parts"] = [{"direction": d, "part": p, "self_cpu_ms": v, "share": v / total}
                       for (d, p), v in parts.most_common()]
    result["ops"] = result["ops"][:40]
    return result


def profile_jax(what: str, calls: int):
    """Compile the case, trace ``calls`` calls; per-thunk CPU ms, the HLO, wall ms/call."""
    import jax
    from jax_cases import FUNCTIONS, blocking_call, compile_fn

    fn, args, carry = FUNCTIONS[what]()
    compiled = compile_fn(fn, args, carry)
    comps, instrs = parse_hlo(compiled.as_text())
    call = blocking_call(compiled, args, carry)
    for _ in range(2):
        call()
    load = load_average()
    per_event = collections.Counter()
    with tempfile.TemporaryDirectory() as trace_dir:
        start = time.perf_counter()
        with jax.profiler.trace(trace_dir):
            for _ in range(calls):
                call()
        wall = (time.perf_counter() - start) / calls
        files = glob.glob(f"{trace_dir}/**/*.xplane.pb", recursive=True)
        profile = jax.profiler.ProfileData.from_file(files[0])
        for plane in profile.planes:
            for line in plane.lines:
                for event in line.events:
                    if event.name in instrs:
                        per_event[event.name] += event.duration_ns / calls / 1e6
    if not per_event:
        raise SystemExit("no XLA op events in the trace: set "
                         "XLA_FLAGS=--xla_cpu_enable_xprof_traceme=true")
    return per_event, comps, instrs, wall, load


def group_jax(per_event, comps, instrs):
    """(kind rows, (direction, part) rows, dot rows) from the per-thunk CPU time."""
    kinds, parts, dots, others = collections.Counter(), collections.Counter(), [], []
    for name, ms in per_event.items():
        lines = body_lines(comps, instrs[name][2])
        ops = {m.group(3) for m in map(INSTR.match, lines) if m}
        names = op_names(lines)
        kind = classify(ops)
        kinds[kind] += ms
        part = part_of(ops, names)
        parts[(direction_of(names), part)] += ms
        if not kind.startswith("dot"):
            others.append({"fusion": name, "part": part, "direction": direction_of(names),
                           "shape": instrs[name][1].split("{")[0], "cpu_ms": ms,
                           "ops": ",".join(sorted(ops - {"parameter", "fusion", "bitcast",
                                                         "constant", "broadcast"}))[:80]})
        if kind.startswith("dot"):
            flops, where = dot_flops(lines, instrs)
            dots.append({"fusion": name, "op": where, "direction": direction_of(names),
                         "shape": instrs[name][1].split("{")[0], "cpu_ms": ms,
                         "gflop": flops / 1e9, "gflops_per_cpu_s": flops / ms / 1e6,
                         "fused_ops": ",".join(sorted(ops - {"parameter", "fusion", "dot",
                                                              "bitcast", "constant"}))[:80]})
    total = sum(kinds.values())
    kind_rows = [{"kind": k, "cpu_ms": v, "share": v / total} for k, v in kinds.most_common()]
    part_rows = [{"direction": d, "part": p, "cpu_ms": v, "share": v / total}
                 for (d, p), v in parts.most_common()]
    dots.sort(key=lambda d: -d["cpu_ms"])
    others.sort(key=lambda d: -d["cpu_ms"])
    return kind_rows, part_rows, dots, others


def main(argv=None) -> None:
    from jax_cases import FUNCTIONS

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--what", choices=sorted(FUNCTIONS), default="encoder_train_b8")
    parser.add_argument("--calls", type=int, default=3)
    parser.add_argument("--top", type=int, default=20)
    parser.add_argument("--torch-python", default="/work/venv-torch/bin/python",
                        help="interpreter with timm, for the timm profile of encoder_train_b8")
    parser.add_argument("--name", default=None, help="results name (default profile_<what>)")
    args = parser.parse_args(argv)

    per_event, comps, instrs, wall, load = profile_jax(args.what, args.calls)
    kind_rows, part_rows, dots, others = group_jax(per_event, comps, instrs)
    total = sum(r["cpu_ms"] for r in kind_rows)
    dot_gflop = sum(d["gflop"] for d in dots)
    dot_ms = sum(d["cpu_ms"] for d in dots)
    summary = {"wall_ms_per_call": wall * 1e3, "op_cpu_ms_per_call": total,
               "dot_gflop": dot_gflop, "dot_gflops_per_cpu_s": dot_gflop / dot_ms * 1e3,
               "load_average": load}
    table = (f"JAX {args.what}: wall {wall * 1e3:.0f} ms/call, op CPU time (summed over "
             f"threads) {total:.0f} ms/call, dots {dot_gflop:.1f} GFLOP at "
             f"{summary['dot_gflops_per_cpu_s']:.0f} GFLOP/s per CPU-second (load {load[0]}).\n\n")
    table += markdown_table(part_rows, ["direction", "part", "cpu_ms", "share"]) + "\n"
    table += markdown_table(kind_rows, ["kind", "cpu_ms", "share"]) + "\n"
    table += markdown_table(dots[:args.top], ["fusion", "op", "direction", "shape", "cpu_ms",
                                              "gflop", "gflops_per_cpu_s", "fused_ops"])
    table += "\n" + markdown_table(others[:args.top], ["fusion", "part", "direction", "shape",
                                                       "cpu_ms", "ops"])
    payload = {"machine": machine_info(), "args": vars(args), "summary": summary,
               "parts": part_rows, "groups": kind_rows, "dots": dots, "others": others}
    if args.what == "encoder_train_b8":
        ref = torch_profile(args.torch_python, args.calls)
        if ref:
            payload["timm"] = ref
            table += (f"\n\ntimm {ref['timm']} (torch {ref['torch']}, {ref['threads']} threads) "
                      f"eager train step, same case: wall {ref['wall_ms_per_call']:.0f} ms/call; "
                      "torch.profiler self CPU time of the calling thread per aten op (intra-op "
                      f"parallel work included; load {ref['load_average'][0]}).\n\n")
            table += markdown_table(ref["parts"], ["direction", "part", "self_cpu_ms",
                                                   "share"]) + "\n"
            table += markdown_table(ref["ops"][:args.top], ["direction", "op", "calls",
                                                            "self_cpu_ms"])
    print(table)
    write_results(args.name or f"profile_{args.what}", payload, table)


if __name__ == "__main__":
    main()
