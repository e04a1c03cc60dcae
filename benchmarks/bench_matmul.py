"""The machine's matmul limit: jitted square matmuls in float32 (and bfloat16), GFLOP/s.

Run: ``JAX_PLATFORMS=cpu nice -n 5 /work/venv/bin/python benchmarks/bench_matmul.py``
Writes ``benchmarks/results/matmul.json`` and ``matmul.md``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import (  # noqa: E402
    load_average,
    machine_info,
    markdown_table,
    measure_matmul_limit,
    write_results,
)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[512, 1024, 2048, 4096])
    parser.add_argument("--dtypes", nargs="+", default=["float32", "bfloat16"])
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args(argv)
    load_before = load_average()
    rows = []
    for dtype in args.dtypes:
        for n in args.sizes:
            result = measure_matmul_limit(n, repeats=args.repeats, dtype=dtype)
            rows.append(result)
            rate, best = result["gflops"], result["best_gflops"]
            print(f"{dtype:9s} n={n:5d}  {rate:7.1f} GFLOP/s (best {best:.1f})", flush=True)
    table = markdown_table(rows, ["dtype", "n", "gflops", "best_gflops", "median_s"])
    write_results(
        "matmul",
        {"machine": machine_info(), "load_average_before": load_before,
         "load_average_after": load_average(), "rows": rows},
        table,
    )
    print(table)


if __name__ == "__main__":
    main()
