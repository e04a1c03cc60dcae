"""Shared helpers for the benchmark scripts: timing, the machine's matmul limit, result files.

Every benchmark reports its figures beside the machine's float32 matmul rate measured in the
same run (``measure_matmul_limit``), the load average at the time, and writes
``benchmarks/results/<name>.json`` plus a Markdown table ``<name>.md`` (atomic writes).
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

RESULTS_DIR = Path(__file__).resolve().parent / "results"


def load_average() -> list[float]:
    """The 1, 5 and 15 minute load averages (other users of the machine skew timings)."""
    return [round(x, 2) for x in os.getloadavg()]


def machine_info() -> dict[str, Any]:
    """CPU model, core count, Python and library versions: what a reader needs to compare
    (``graspformer_jax.environment.machine_record``, plus the CPU model under ``cpu_model``
    and the devices)."""
    from graspformer_jax import environment

    info: dict[str, Any] = {"platform": platform.platform(), **environment.machine_record()}
    info["cpu_model"] = info["cpu"]["model"]
    info["jax"] = info["libraries"]["jax"]
    import jax

    info["devices"] = [str(d) for d in jax.devices()]
    return info


def time_calls(
    fn: Callable[[], Any], warmup: int = 2, repeats: int = 7, block: Callable[[Any], Any] = None
) -> dict[str, float]:
    """Seconds per call of ``fn``: median, min and all ``repeats`` after ``warmup`` calls.

    ``block`` waits for the result (default ``jax.block_until_ready``) so that asynchronous
    dispatch is not mistaken for speed.
    """
    if block is None:
        import jax

        block = jax.block_until_ready
    for _ in range(warmup):
        block(fn())
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        block(fn())
        times.append(time.perf_counter() - start)
    return {
        "median_s": statistics.median(times),
        "min_s": min(times),
        "times_s": [round(t, 5) for t in times],
    }


def time_budgeted(fn: Callable[[], Any], *, budget_s: float, max_calls: int,
                  min_calls: int = 3, warmup: int = 2, block: Callable[[Any], Any] = None) -> dict:
    """Seconds per call of ``fn`` after ``warmup`` calls, for up to ``max_calls`` calls or until
    ``budget_s`` seconds have passed (at least ``min_calls``): median, p99, min, the count and
    whether the budget stopped it. ``block`` as in :func:`time_calls`."""
    if block is None:
        import jax

        block = jax.block_until_ready
    start = time.perf_counter()
    for _ in range(warmup):
        block(fn())
    times: list[float] = []
    while len(times) < max_calls and (len(times) < min_calls
                                      or time.perf_counter() - start < budget_s):
        t0 = time.perf_counter()
        block(fn())
        times.append(time.perf_counter() - t0)
    ordered = sorted(times)
    p99 = ordered[min(len(ordered) - 1, int(round(0.99 * (len(ordered) - 1))))]
    return {"median_s": statistics.median(times), "p99_s": p99, "min_s": ordered[0],
            "calls": len(times), "stopped_by_budget": len(times) < max_calls}


def measure_matmul_limit(n: int = 2048, repeats: int = 9, dtype: str = "float32") -> dict:
    """FLOP/s of an ``n x n`` jitted matmul on the default device: the machine's practical limit.

    Returns ``{"gflops": median rate, "best_gflops": best rate, ...}`` counting 2 n^3 FLOPs.
    """
    import jax
    import jax.numpy as jnp

    keys = jax.random.split(jax.random.key(0))
    a = jax.random.normal(keys[0], (n, n), dtype)
    b = jax.random.normal(keys[1], (n, n), dtype)
    matmul = jax.jit(jnp.matmul)
    timing = time_calls(lambda: matmul(a, b), warmup=2, repeats=repeats)
    flops = 2.0 * n**3
    return {
        "n": n,
        "dtype": dtype,
        "gflops": flops / timing["median_s"] / 1e9,
        "best_gflops": flops / timing["min_s"] / 1e9,
        "median_s": timing["median_s"],
    }


def make_matmul(n: int = 2048, dtype: str = "float32"):
    """A jitted ``n x n`` matmul and its operands: ``(call, flops_per_call)``."""
    import jax
    import jax.numpy as jnp

    keys = jax.random.split(jax.random.key(0))
    a = jax.random.normal(keys[0], (n, n), dtype)
    b = jax.random.normal(keys[1], (n, n), dtype)
    matmul = jax.jit(jnp.matmul)
    return (lambda: matmul(a, b)), 2.0 * n**3


def time_interleaved(fn: Callable[[], Any], warmup: int = 2, repeats: int = 7,
                     n: int = 2048) -> dict:
    """Time ``fn`` and a jitted ``n x n`` float32 matmul alternately, call for call.

    On a machine shared with other jobs the available CPU changes from second to second; a
    fraction of the matmul limit is only meaningful when both rates see the same load. Returns
    ``median_s``/``min_s``/``times_s`` of ``fn`` and ``matmul_gflops`` (median over the
    interleaved matmul calls) plus ``matmul_best_gflops``.
    """
    import jax

    matmul, flops = make_matmul(n)
    for _ in range(warmup):
        jax.block_until_ready(fn())
        jax.block_until_ready(matmul())
    times, mm = [], []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - start)
        for _ in range(3):  # a matmul call is short: take the best of three per slot
            start = time.perf_counter()
            jax.block_until_ready(matmul())
            mm.append(time.perf_counter() - start)
    slots = [min(mm[i:i + 3]) for i in range(0, len(mm), 3)]
    return {
        "median_s": statistics.median(times),
        "min_s": min(times),
        "times_s": [round(t, 5) for t in times],
        "matmul_gflops": flops / statistics.median(slots) / 1e9,
        "matmul_best_gflops": flops / min(slots) / 1e9,
    }


def compiled_flops(compiled) -> float:
    """FLOPs of one call of a compiled XLA executable, from its cost analysis (0 if unknown)."""
    analysis = compiled.cost_analysis()
    if isinstance(analysis, Sequence) and not isinstance(analysis, dict):
        analysis = analysis[0] if analysis else {}
    return float((analysis or {}).get("flops", 0.0))


def peak_rss_of(command: Sequence[str], env: dict | None = None, timeout: float = 900) -> dict:
    """Run ``command`` in a subprocess under ``/usr/bin/time -v``: its max RSS and exit status.

    Returns ``{"max_rss_mib": float, "returncode": int, "stdout": str, "stderr_tail": str}``.
    """
    full = ["/usr/bin/time", "-v", *command]
    proc = subprocess.run(
        full, capture_output=True, text=True, env=env, timeout=timeout, check=False
    )
    rss_kib = None
    for line in proc.stderr.splitlines():
        if "Maximum resident set size" in line:
            rss_kib = int(line.rsplit(":", 1)[1])
    return {
        "max_rss_mib": None if rss_kib is None else rss_kib / 1024,
        "returncode": proc.returncode,
        "stdout": proc.stdout,
        "stderr_tail": proc.stderr[-2000:],
    }


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file and ``os.replace``, mode 0644 (as
    ``graspformer_jax.fileio`` does; not imported here: ``bench_torch.py`` runs in a venv
    without the package)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.chmod(tmp, 0o644)  # mkstemp makes it private
    os.replace(tmp, path)


def markdown_table(rows: Sequence[dict], columns: Sequence[str]) -> str:
    """A GitHub Markdown table of ``rows`` (dicts) restricted to ``columns``."""

    def cell(value):
        if isinstance(value, float):
            return f"{value:.3g}" if abs(value) < 100 else f"{value:.0f}"
        return "" if value is None else str(value)

    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(cell(row.get(c)) for c in columns) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def write_results(name: str, payload: dict, table: str, results_dir: Path = RESULTS_DIR) -> Path:
    """Write ``<name>.json`` (payload + command line + time) and ``<name>.md`` (the table)."""
    payload = {
        "benchmark": name,
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        **payload,
    }
    json_path = results_dir / f"{name}.json"
    write_atomic(json_path, json.dumps(payload, indent=2, default=str) + "\n")
    header = f"<!-- {payload['command']} at {payload['utc']} -->\n"
    write_atomic(results_dir / f"{name}.md", header + table)
    return json_path
