"""Load benchmark of ``python -m experiments.serve`` on loopback, against the in-process
predictor in the same run.

    python benchmarks/bench_serve.py                      # the shipped cornell model
    python benchmarks/bench_serve.py --quick --checkpoint bundle/

Starts the service as a subprocess on 127.0.0.1 (a free port), then for 1, 4 and 16
concurrent clients (``--clients``) sends the same PNG (``--image``) for ``--seconds`` or
``--requests`` requests, whichever ends first, each client waiting for its answer before the
next request. Reports per level: p50 / p95 / p99 latency, requests/s, errors (anything but a
200 with grasps), the service's resident memory (RSS) before and after, and the model calls'
batch sizes (``/health``). Before the load, with the service idle, it times the in-process
predictor (``inference.load`` of the same bundle) on the decoded image (``predict``) and on
the encoded file (decode + ``predict``), so that the service's overhead is measured in the
same run. After the load it times a new process's first grasps (``inference.load`` +
``predict``) with an empty compilation cache and then with the cache that run filled.
Writes ``benchmarks/results/serve.json`` and ``serve.md`` (``--out`` elsewhere).
Goals (issue): 0 errors, flat memory, 1-client overhead <= 15 %, 16-client throughput
>= 1.5x 1-client, p99 <= 3x p50, a second process's first grasps <= 2 s.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import aiohttp  # the optional extra 'serve' (and 'dev')
import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.common import (  # noqa: E402
    RESULTS_DIR,
    load_average,
    machine_info,
    markdown_table,
    write_results,
)
from graspformer_jax import inference  # noqa: E402
from graspformer_jax.inference.service import decode_body  # noqa: E402  (needs aiohttp)

IMAGE = ROOT / "graspformer_jax" / "assets" / "cornell_mini" / "01" / "pcd0105r.png"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python benchmarks/bench_serve.py",
                                description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", default=None, metavar="DIR",
                   help="bundle or checkpoint to serve (default: the shipped --model)")
    p.add_argument("--model", default="cornell",
                   help="shipped model to serve without --checkpoint (default: %(default)s)")
    p.add_argument("--image", default=str(IMAGE),
                   help="the PNG every request sends (default: a 640x480 Cornell image)")
    p.add_argument("--clients", default="1,4,16",
                   help="concurrent client counts, comma-separated (default: %(default)s)")
    p.add_argument("--seconds", type=float, default=60.0,
                   help="time bound per client count (default: %(default)s)")
    p.add_argument("--requests", type=int, default=1000,
                   help="request bound per client count (default: %(default)s)")
    p.add_argument("--in-process", type=int, default=50,
                   help="in-process predictor calls timed (default: %(default)s)")
    p.add_argument("--max-batch", type=int, default=None,
                   help="the service's --max-batch (default: the service's own)")
    p.add_argument("--quick", action="store_true",
                   help="a short check: 6 s / 40 requests per level, 10 in-process calls, "
                        "written as serve_quick.{json,md} (default: the full run)")
    p.add_argument("--out", default=str(RESULTS_DIR),
                   help="results folder (default: benchmarks/results)")
    return p


def rss_mb(pid: int) -> float:
    """Resident memory of process ``pid``, MiB (Linux /proc)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return round(int(line.split()[1]) / 1024, 1)
    return float("nan")


def start_service(args) -> tuple[subprocess.Popen, str, list[str]]:
    """The service as a subprocess; ``(process, base URL, its start-up lines)``."""
    which = ["--checkpoint", args.checkpoint] if args.checkpoint else ["--model", args.model]
    extra = ["--max-batch", str(args.max_batch)] if args.max_batch else []
    proc = subprocess.Popen([sys.executable, "-m", "experiments.serve", *which, "--port", "0",
                             *extra], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})
    lines = []
    for line in proc.stdout:
        lines.append(line.rstrip())
        if line.startswith("ready: "):
            return proc, line.split()[1], lines
    raise SystemExit("the service did not start:\n" + "\n".join(lines))


def percentiles(ms: list[float]) -> dict:
    if not ms:
        return {"p50_ms": None, "p95_ms": None, "p99_ms": None}
    a = np.asarray(ms)
    return {f"p{q}_ms": round(float(np.percentile(a, q)), 1) for q in (50, 95, 99)}


FIRST_CALL = """
import sys, time
t0 = time.perf_counter()
from graspformer_jax import inference
model = inference.load(sys.argv[1])
grasps = model.predict(sys.argv[2])
print(len(grasps), round(time.perf_counter() - t0, 3))
"""


def first_call(target: str, image: Path, cache: Path) -> dict:
    """Seconds from starting a Python process to its first grasps (``inference.load`` +
    ``predict``), with an empty compilation cache, then again with the cache it filled."""
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env.update(GRASPFORMER_JAX_CACHE=str(cache), PYTHONPATH=str(ROOT))
    out = {}
    for name in ("empty_cache", "filled_cache"):
        t0 = time.perf_counter()
        done = subprocess.run([sys.executable, "-c", FIRST_CALL, target, str(image)],
                              capture_output=True, text=True, env=env, cwd=ROOT, check=True)
        n, inside = done.stdout.split()[-2:]
        out[name] = {"process_s": round(time.perf_counter() - t0, 2),
                     "after_interpreter_start_s": float(inside), "grasps": int(n)}
    return out


def in_process(target: str, image: Path, calls: int) -> dict:
    """Latency of the in-process predictor on the decoded image and on the file's bytes."""
    predictor = inference.load(target)
    data = image.read_bytes()
    rgb = cv2.cvtColor(cv2.imread(str(image)), cv2.COLOR_BGR2RGB)
    predictor.predict(rgb)
    out = {}
    for name, fn in (("predict", lambda: predictor.predict(rgb)),
                     ("decode_and_predict", lambda: predictor.predict(decode_body(data)[0]))):
        ms = []
        for _ in range(calls):
            t0 = time.perf_counter()
            fn()
            ms.append(1000 * (time.perf_counter() - t0))
        out[name] = {"calls": calls, **percentiles(ms),
                     "mean_ms": round(statistics.fmean(ms), 1)}
    return out


async def load_level(url: str, data: bytes, clients: int, seconds: float,
                     requests: int) -> dict:
    """``clients`` concurrent clients until ``seconds`` or ``requests`` is reached."""
    latencies, errors, sent = [], [], 0
    deadline = time.perf_counter() + seconds

    async def client(session):
        nonlocal sent
        while sent < requests and time.perf_counter() < deadline:
            sent += 1
            t0 = time.perf_counter()
            try:
                async with session.post(f"{url}/predict", data=data,
                                        headers={"Content-Type": "image/png"}) as resp:
                    body = await resp.json()
                    ok = resp.status == 200 and "grasps" in body
            except (aiohttp.ClientError, asyncio.TimeoutError) as err:
                ok, body = False, {"error": repr(err)}
            if ok:
                latencies.append(1000 * (time.perf_counter() - t0))
            else:
                errors.append(str(body)[:200])

    t0 = time.perf_counter()
    connector = aiohttp.TCPConnector(limit=clients)
    async with aiohttp.ClientSession(connector=connector) as session:
        await asyncio.gather(*(client(session) for _ in range(clients)))
    wall = time.perf_counter() - t0
    return {"clients": clients, "requests": len(latencies) + len(errors),
            "errors": len(errors), "error_samples": errors[:3], "seconds": round(wall, 2),
            "req_per_s": round(len(latencies) / wall, 2), **percentiles(latencies)}


async def get_json(url: str) -> dict:
    async with aiohttp.ClientSession() as session, session.get(url) as resp:
        return await resp.json()


def run(args) -> dict:
    """Start, measure in process, load each level, stop; the JSON payload."""
    if args.quick:
        args.seconds, args.requests, args.in_process = 6.0, 40, 10
    image = Path(args.image)
    data = image.read_bytes()
    proc, url, startup = start_service(args)
    try:
        rss_start = rss_mb(proc.pid)
        local = in_process(args.checkpoint or args.model, image, args.in_process)
        levels = []
        for clients in (int(c) for c in args.clients.split(",")):
            before = rss_mb(proc.pid)
            calls = asyncio.run(get_json(f"{url}/health"))["batches"]
            level = asyncio.run(load_level(url, data, clients, args.seconds, args.requests))
            after = asyncio.run(get_json(f"{url}/health"))["batches"]
            level.update(rss_before_mb=before, rss_after_mb=rss_mb(proc.pid),
                         batches={k: v - calls.get(k, 0) for k, v in after.items()
                                  if v > calls.get(k, 0)})  # this level's model calls
            levels.append(level)
            print(level, flush=True)
        model = asyncio.run(get_json(f"{url}/model"))
    finally:
        proc.terminate()
        proc.wait(timeout=120)
    with tempfile.TemporaryDirectory(prefix="bench-serve-cache-") as cache:
        first = first_call(args.checkpoint or args.model, image, Path(cache))
    return {"service": {"url": url, "startup": startup, "rss_start_mb": rss_start,
                        "exit_code": proc.returncode, "model": model},
            "in_process": local, "first_call": first, "levels": levels,
            "goals": {**goals(local, levels),
                      "second_process_first_grasps_s": first["filled_cache"]["process_s"]},
            "load_average_after": load_average(), "machine": machine_info(),
            "bounds": {"seconds": args.seconds, "requests": args.requests}}


def goals(local: dict, levels: list[dict]) -> dict:
    """The issue's goals, measured."""
    by = {lv["clients"]: lv for lv in levels}
    one, many = by.get(1), by.get(16)
    out = {"errors": sum(lv["errors"] for lv in levels),
           "rss_growth_mb": round(levels[-1]["rss_after_mb"] - levels[0]["rss_before_mb"], 1)}
    if one and one["p50_ms"]:
        out["overhead_1_client"] = round(one["p50_ms"] / local["predict"]["p50_ms"] - 1, 3)
    if one and many and one["req_per_s"]:
        out["throughput_16_over_1"] = round(many["req_per_s"] / one["req_per_s"], 2)
        out["p99_over_p50_16"] = round(many["p99_ms"] / many["p50_ms"], 2) \
            if many["p50_ms"] else None
    return out


def table(payload: dict) -> str:
    local = payload["in_process"]
    rows = [{"clients": "in-process", "requests": local["predict"]["calls"], "errors": 0,
             "req/s": round(1000 / local["predict"]["mean_ms"], 2),
             "p50 ms": local["predict"]["p50_ms"], "p95 ms": local["predict"]["p95_ms"],
             "p99 ms": local["predict"]["p99_ms"], "RSS MiB": "", "batches": ""}]
    for lv in payload["levels"]:
        rows.append({"clients": lv["clients"], "requests": lv["requests"],
                     "errors": lv["errors"], "req/s": lv["req_per_s"], "p50 ms": lv["p50_ms"],
                     "p95 ms": lv["p95_ms"], "p99 ms": lv["p99_ms"],
                     "RSS MiB": f"{lv['rss_before_mb']} -> {lv['rss_after_mb']}",
                     "batches": " ".join(f"{k}x{v}" for k, v in lv["batches"].items())})
    cols = ["clients", "requests", "errors", "req/s", "p50 ms", "p95 ms", "p99 ms", "RSS MiB",
            "batches"]
    g = payload["goals"]
    return (f"# Service load: {payload['service']['model']['model']} on loopback\n\n"
            + markdown_table(rows, cols)
            + f"\nGoals: errors {g['errors']}; RSS growth {g['rss_growth_mb']} MiB; 1-client "
              f"overhead {g.get('overhead_1_client')}; 16/1 throughput "
              f"{g.get('throughput_16_over_1')}; p99/p50 at 16 {g.get('p99_over_p50_16')}; "
              f"a second process's first grasps {g['second_process_first_grasps_s']} s. "
              f"Load average after: {payload['load_average_after']}.\n")


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    payload = run(args)
    name = "serve_quick" if args.quick else "serve"
    path = write_results(name, payload, table(payload), Path(args.out))
    print(table(payload))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
