"""Load, soak and stop benchmark of ``python -m experiments.serve`` on loopback, against the
in-process predictor and (``--baseline``) another version of the service in the same run.

    python benchmarks/bench_serve.py                      # the shipped cornell model
    python benchmarks/bench_serve.py --baseline /tmp/serve-before   # before/after, alternately
    python benchmarks/bench_serve.py --max-batch-sweep 2,4,8,16 --parts sweep
    python benchmarks/bench_serve.py --quick --checkpoint bundle/

Starts the service as a subprocess on 127.0.0.1 (a free port); each client sends the same PNG
(``--image``) and waits for its answer before the next request. Parts (``--parts``):

* ``table``: for 1, 4 and 16 concurrent clients (``--clients``), ``--seconds`` or
  ``--requests`` requests, whichever ends first: p50 / p95 / p99 latency, requests/s, errors
  (anything but a 200 with grasps), the service's resident memory (RSS) before and after, and
  the model calls' batch sizes (``/health``). With ``--baseline DIR`` (a source tree of
  another version, e.g. ``git archive`` of main) its service runs beside this one and each
  level runs on this one, then on it, ``--rounds`` times, alternately. At the start of each
  round, with the services idle, the in-process predictor (``inference.load`` of the same
  bundle) is timed on the decoded image (``predict``) and on the file's bytes (decode +
  ``predict``: what the 1-client overhead is measured against), pooled over the rounds.
* ``soak``: ``--soak`` requests at 1 client, then at 16, with the RSS sampled every 0.25 s
  against the requests answered: its slope after the first 500 requests (MiB per 1,000, a
  least-squares line) and the RSS after the first 1, 10, 100 and 500 requests.
  ``--soak-env VAR=VALUE`` adds a 16-client soak of a service run with that environment
  (e.g. a glibc malloc setting), to compare.
* ``alloc``: what the first batches allocate, in a fresh process doing what the service's
  threads do: the RSS after loading, after the warm-up on the model thread, after each 10
  batch-8 calls there, and after each 50 decodes + crops on the read threads.
* ``stop``: SIGTERM to a fresh service (once per ``--grace-s`` value) while 16 clients send
  ordinary requests and four large JPEGs (``--big-mb``) are being uploaded: every request
  sent before the signal must be answered (200 or 503); the seconds to exit.
* ``sweep``: with ``--max-batch-sweep``, the 16-client level on a service of each
  ``--max-batch``.
* ``first``: a new process's first grasps (``inference.load`` + ``predict``) with an empty
  compilation cache and then with the cache that run filled.

Writes ``benchmarks/results/serve.json`` and ``serve.md`` (``--name``; ``--quick``:
``serve_quick.*``; ``--out`` elsewhere). Goals (issue): 0 errors; every request received
before SIGTERM answered, exit within grace + 2 s; RSS slope after 500 requests <= 10 MiB
per 1,000 at each client count; 1-client overhead <= 15 % over in-process decode + predict;
16-client throughput >= 1.5x 1-client; p99 <= 3x p50; a second process's first grasps <= 2 s.
"""

from __future__ import annotations

import argparse
import ast
import asyncio
import os
import signal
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
PARTS = ("table", "soak", "alloc", "stop", "sweep", "first")
SOAK_WARM_UP = 500  # requests before the RSS slope is fitted (the goal)
SAMPLE_S = 0.25


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python benchmarks/bench_serve.py",
                                description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", default=None, metavar="DIR",
                   help="bundle or checkpoint to serve (default: the shipped --model)")
    p.add_argument("--model", default="cornell",
                   help="shipped model to serve without --checkpoint (default: %(default)s)")
    p.add_argument("--tta", default="none", metavar="SPEC",
                   help="the test-time augmentation served and timed in process ('none': one "
                        "pass, the robot's fast path, whatever the bundle records; a spec, "
                        "e.g. flip,rot90: that many views a frame; default: %(default)s)")
    p.add_argument("--image", default=str(IMAGE),
                   help="the PNG every request sends (default: a 640x480 Cornell image)")
    p.add_argument("--parts", default="table,soak,alloc,stop,first",
                   help=f"what to run, comma-separated, of {', '.join(PARTS)} "
                        "(default: %(default)s)")
    p.add_argument("--clients", default="1,4,16",
                   help="concurrent client counts, comma-separated (default: %(default)s)")
    p.add_argument("--seconds", type=float, default=20.0,
                   help="time bound per level (default: %(default)s)")
    p.add_argument("--requests", type=int, default=600,
                   help="request bound per level (default: %(default)s)")
    p.add_argument("--rounds", type=int, default=1,
                   help="times each level runs on each service, alternately (default: "
                        "%(default)s)")
    p.add_argument("--baseline", default=None, metavar="DIR",
                   help="a source tree of another version of the service, run beside this "
                        "one in the table, alternately (default: none)")
    p.add_argument("--soak", type=int, default=3000,
                   help="requests per soak level, at 1 client then 16 (default: %(default)s)")
    p.add_argument("--soak-env", default=None, metavar="VAR=VALUE",
                   help="also soak, at 16 clients, a service run with this environment "
                        "variable (default: none)")
    p.add_argument("--in-process", type=int, default=50,
                   help="in-process predictor calls timed (default: %(default)s)")
    p.add_argument("--max-batch", type=int, default=None,
                   help="the service's --max-batch (default: the service's own)")
    p.add_argument("--max-batch-sweep", default="2,4,8,16",
                   help="--max-batch values the sweep part serves (default: %(default)s)")
    p.add_argument("--grace-s", default="10,1",
                   help="the stop part's --grace-s values, one stop each, comma-separated "
                        "(default: %(default)s: the default, and one the large uploads outlast)")
    p.add_argument("--big-mb", type=float, default=56.0,
                   help="size of each of the stop part's four large JPEGs (default: "
                        "%(default)s)")
    p.add_argument("--quick", action="store_true",
                   help="a short check: 6 s / 40 requests per level, a 600-request soak, "
                        "10 in-process calls, 8 MB JPEGs, written as serve_quick.{json,md} "
                        "(default: the full run)")
    p.add_argument("--name", default="serve",
                   help="results file name: NAME.json and NAME.md (default: %(default)s; "
                        "--quick: NAME_quick)")
    p.add_argument("--out", default=str(RESULTS_DIR),
                   help="results folder (default: benchmarks/results)")
    return p


# ----------------------------------------------------------------------------- the service


def rss_mb(pid: int) -> float:
    """Resident memory of process ``pid``, MiB (Linux /proc)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return round(int(line.split()[1]) / 1024, 1)
    return float("nan")


def start_service(args, root: Path = ROOT, extra=(),
                  env=None) -> tuple[subprocess.Popen, str, list]:
    """The service of the source tree ``root`` as a subprocess (``env``: more environment
    variables); ``(process, base URL, its start-up lines)``."""
    which = ["--checkpoint", args.checkpoint] if args.checkpoint else ["--model", args.model]
    if args.max_batch and "--max-batch" not in extra:
        extra = ["--max-batch", str(args.max_batch), *extra]
    proc = subprocess.Popen([sys.executable, "-m", "experiments.serve", *which, "--port", "0",
                             "--tta", args.tta, *extra], cwd=root, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True,
                            env={**os.environ, "PYTHONPATH": str(root), **(env or {})})
    lines = []
    for line in proc.stdout:
        lines.append(line.rstrip())
        if line.startswith("ready: "):
            return proc, line.split()[1], lines
    raise SystemExit("the service did not start:\n" + "\n".join(lines))


def cpu_s(pid: int) -> float:
    """CPU seconds (user + system) process ``pid`` has used (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def stop_service(proc: subprocess.Popen) -> tuple[int, list[str]]:
    """SIGTERM, then its exit status and the lines it printed after ``ready:``."""
    proc.terminate()
    out, _ = proc.communicate(timeout=120)
    return proc.returncode, out.splitlines()


async def get_json(url: str) -> dict:
    async with aiohttp.ClientSession() as session, session.get(url) as resp:
        return await resp.json()


def percentiles(ms: list[float]) -> dict:
    if not ms:
        return {"p50_ms": None, "p95_ms": None, "p99_ms": None}
    a = np.asarray(ms)
    return {f"p{q}_ms": round(float(np.percentile(a, q)), 1) for q in (50, 95, 99)}


# ----------------------------------------------------------------------------- in process


def in_process_times(predictor, image: Path, calls: int) -> dict[str, list[float]]:
    """Milliseconds and CPU milliseconds of ``calls`` in-process predictor calls on the
    decoded image (``predict``) and on the file's bytes (``decode_and_predict``)."""
    data = image.read_bytes()
    rgb = cv2.cvtColor(cv2.imread(str(image)), cv2.COLOR_BGR2RGB)
    predictor.predict(rgb)
    out = {}
    for name, fn in (("predict", lambda: predictor.predict(rgb)),
                     ("decode_and_predict", lambda: predictor.predict(decode_body(data)[0]))):
        ms, cpu = [], []
        for _ in range(calls):
            t0, c0 = time.perf_counter(), time.process_time()
            fn()
            ms.append(1000 * (time.perf_counter() - t0))
            cpu.append(1000 * (time.process_time() - c0))
        out[name], out[f"{name}_cpu"] = ms, cpu
    return out


def in_process_summary(rounds: list[dict]) -> dict:
    """The rounds' in-process calls pooled: per kind the calls, p50 / p95 / p99, mean and
    CPU ms per call."""
    out = {}
    for name in ("predict", "decode_and_predict"):
        ms = [t for r in rounds for t in r[name]]
        cpu = [t for r in rounds for t in r[f"{name}_cpu"]]
        out[name] = {"calls": len(ms), **percentiles(ms), "mean_ms": round(statistics.fmean(ms), 1),
                     "cpu_ms_per_call": round(statistics.fmean(cpu), 1)}
    return out


FIRST_CALL = """
import sys, time
t0 = time.perf_counter()
from graspformer_jax import inference
model = inference.load(sys.argv[1], tta=sys.argv[3])
grasps = model.predict(sys.argv[2])
print(len(grasps), round(time.perf_counter() - t0, 3))
"""


def first_call(target: str, image: Path, cache: Path, tta: str = "none") -> dict:
    """Seconds from starting a Python process to its first grasps (``inference.load`` with
    ``tta`` + ``predict``), with an empty compilation cache, then again with the cache it filled."""
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env.update(GRASPFORMER_JAX_CACHE=str(cache), PYTHONPATH=str(ROOT))
    out = {}
    for name in ("empty_cache", "filled_cache"):
        t0 = time.perf_counter()
        done = subprocess.run([sys.executable, "-c", FIRST_CALL, target, str(image), tta],
                              capture_output=True, text=True, env=env, cwd=ROOT, check=True)
        n, inside = done.stdout.split()[-2:]
        out[name] = {"process_s": round(time.perf_counter() - t0, 2),
                     "after_interpreter_start_s": float(inside), "grasps": int(n)}
    return out


# ----------------------------------------------------------------------------- load


async def post_image(session, url: str, data: bytes) -> tuple[bool, str]:
    """One ``POST /predict``: (a 200 with grasps?, what went wrong)."""
    try:
        async with session.post(f"{url}/predict", data=data,
                                headers={"Content-Type": "image/png"}) as resp:
            body = await resp.json()
            return resp.status == 200 and "grasps" in body, str(body)[:200]
    except (aiohttp.ClientError, asyncio.TimeoutError) as err:
        return False, repr(err)[:200]


async def load_level(url: str, data: bytes, clients: int, seconds: float, requests: int,
                     pid: int | None = None) -> dict:
    """``clients`` concurrent clients until ``seconds`` or ``requests`` is reached; with
    ``pid``, the RSS sampled every :data:`SAMPLE_S` against the requests answered."""
    latencies, errors, samples, sent = [], [], [], 0
    deadline = time.perf_counter() + seconds

    async def client(session):
        nonlocal sent
        while sent < requests and time.perf_counter() < deadline:
            sent += 1
            t0 = time.perf_counter()
            ok, why = await post_image(session, url, data)
            if ok:
                latencies.append(1000 * (time.perf_counter() - t0))
            else:
                errors.append(why)

    async def sample():
        t0 = time.perf_counter()
        while True:
            samples.append((round(time.perf_counter() - t0, 2), len(latencies) + len(errors),
                            rss_mb(pid)))
            await asyncio.sleep(SAMPLE_S)

    t0 = time.perf_counter()
    sampler = asyncio.create_task(sample()) if pid else None
    connector = aiohttp.TCPConnector(limit=clients)
    async with aiohttp.ClientSession(connector=connector) as session:
        await asyncio.gather(*(client(session) for _ in range(clients)))
    wall = time.perf_counter() - t0
    if sampler:
        sampler.cancel()
        samples.append((round(wall, 2), len(latencies) + len(errors), rss_mb(pid)))
    return {"clients": clients, "requests": len(latencies) + len(errors),
            "errors": len(errors), "error_samples": errors[:3], "seconds": round(wall, 2),
            "req_per_s": round(len(latencies) / wall, 2), **percentiles(latencies),
            **({"rss_samples": samples} if pid else {})}


def measured_level(url: str, pid: int, data: bytes, clients: int, seconds: float,
                   requests: int, sampled: bool = False) -> dict:
    """:func:`load_level` with the RSS before and after and this level's batch sizes."""
    before, cpu_before = rss_mb(pid), cpu_s(pid)
    calls = asyncio.run(get_json(f"{url}/health"))["batches"]
    level = asyncio.run(load_level(url, data, clients, seconds, requests,
                                   pid if sampled else None))
    after = asyncio.run(get_json(f"{url}/health"))["batches"]
    cpu = cpu_s(pid) - cpu_before
    level.update(rss_before_mb=before, rss_after_mb=rss_mb(pid),
                 service_cpu_ms_per_request=round(1000 * cpu / max(1, level["requests"]), 1),
                 service_cores=round(cpu / level["seconds"], 2),
                 batches={k: v - calls.get(k, 0) for k, v in after.items()
                          if v > calls.get(k, 0)})
    return level


def table_part(args, data: bytes) -> dict:
    """The client table on this service (and the baseline's, alternately), and the
    in-process predictor timed while they are idle."""
    services = {"this": start_service(args)}
    if args.baseline:
        services["baseline"] = start_service(args, Path(args.baseline))
    try:
        rss_start = {k: rss_mb(proc.pid) for k, (proc, _, _) in services.items()}
        predictor = inference.load(args.checkpoint or args.model, tta=args.tta)
        levels, local_rounds = {k: [] for k in services}, []
        for round_ in range(args.rounds):
            # in process, then each level on each service: the same load for all, alternately
            local_rounds.append(in_process_times(predictor, Path(args.image), args.in_process))
            for clients in (int(c) for c in args.clients.split(",")):
                for name in sorted(services, reverse=True):  # this, then the baseline
                    proc, url, _ = services[name]
                    level = measured_level(url, proc.pid, data, clients, args.seconds,
                                           args.requests)
                    levels[name].append({**level, "round": round_})
                    print(f"{name} {clients} clients: {level['req_per_s']} req/s, p50 "
                          f"{level['p50_ms']} ms, errors {level['errors']}", flush=True)
        model = asyncio.run(get_json(f"{services['this'][1]}/model"))
        local = in_process_summary(local_rounds)
    finally:
        stopped = {k: stop_service(proc) for k, (proc, _, _) in services.items()}
    return {"in_process": local, "levels": levels, "model": model, "rss_start_mb": rss_start,
            "startup": {k: lines for k, (_, _, lines) in services.items()},
            "exit_codes": {k: code for k, (code, _) in stopped.items()}}


# ----------------------------------------------------------------------------- soak


def rss_slope(samples, after: int = SOAK_WARM_UP) -> float | None:
    """MiB per 1,000 requests: the least-squares slope of RSS against requests answered over
    the samples past the first ``after`` requests (None: too few)."""
    pts = np.asarray([(n, rss) for _, n, rss in samples if n >= after], np.float64)
    if len(pts) < 3 or np.ptp(pts[:, 0]) == 0:
        return None
    return round(float(np.polyfit(pts[:, 0], pts[:, 1], 1)[0]) * 1000, 2)


def rss_at(samples, counts=(1, 10, 100, 500)) -> dict:
    """The RSS at the first sample with at least each count of requests answered."""
    out = {}
    for c in counts:
        hit = next((rss for _, n, rss in samples if n >= c), None)
        if hit is not None:
            out[str(c)] = hit
    return out


def soak_level(url: str, pid: int, data: bytes, clients: int, requests: int) -> dict:
    """``requests`` requests at ``clients`` clients, RSS sampled, its slope and first steps."""
    level = measured_level(url, pid, data, clients, 3600.0, requests, sampled=True)
    level.update(rss_slope_mib_per_1000=rss_slope(level["rss_samples"]),
                 rss_after_requests=rss_at(level["rss_samples"]))
    print(f"soak {clients} clients: {level['requests']} requests, {level['req_per_s']} req/s, "
          f"RSS {level['rss_before_mb']} -> {level['rss_after_mb']} MiB, slope after "
          f"{SOAK_WARM_UP}: {level['rss_slope_mib_per_1000']} MiB/1000", flush=True)
    return level


def soak_part(args, data: bytes) -> dict:
    """``--soak`` requests at 1 client, then at 16, on a fresh service, RSS sampled; with
    ``--soak-env``, 16 clients on a service run with it."""
    proc, url, lines = start_service(args)
    try:
        start = rss_mb(proc.pid)
        levels = [soak_level(url, proc.pid, data, c, args.soak) for c in (1, 16)]
    finally:
        code, _ = stop_service(proc)
    out = {"rss_start_mb": start, "levels": levels, "exit_code": code, "startup": lines}
    if args.soak_env:
        name, _, value = args.soak_env.partition("=")
        proc, url, _ = start_service(args, env={name: value})
        try:
            out["with_env"] = {"env": args.soak_env, "rss_start_mb": rss_mb(proc.pid),
                               **soak_level(url, proc.pid, data, 16, args.soak)}
        finally:
            stop_service(proc)
    return out


ALLOC = """
import concurrent.futures as cf, sys
from pathlib import Path
import numpy as np
from graspformer_jax import inference
from graspformer_jax.inference.service import decode_body, READ_THREADS

def rss():
    for line in open("/proc/self/status"):
        if line.startswith("VmRSS:"):
            return round(int(line.split()[1]) / 1024, 1)

steps = [("loaded", rss())]
p = inference.load(sys.argv[1], precompile=False, tta="none")  # the device path itself
steps.append(("model loaded", rss()))
model = cf.ThreadPoolExecutor(1)
model.submit(p.warm_up, (1, 2, 4, 8)).result()
steps.append(("warm-up (batch 1, 2, 4, 8) on the model thread", rss()))
x = np.random.default_rng(0).integers(0, 256, (8, p.image_size, p.image_size, 3), np.uint8)
for i in range(3):
    model.submit(lambda: [p.run_batch(x) for _ in range(10)]).result()
    steps.append((f"{10 * (i + 1)} batch-8 calls on the model thread", rss()))
data = Path(sys.argv[2]).read_bytes()
readers = cf.ThreadPoolExecutor(READ_THREADS)
for i in range(3):
    list(readers.map(lambda _: p.prepare(decode_body(data)[0]), range(50)))
    steps.append((f"{50 * (i + 1)} decodes + crops on {READ_THREADS} read threads", rss()))
print(repr(steps))
"""


def alloc_part(args) -> list:
    """What the first batches allocate (:data:`ALLOC` in a fresh process): ``[step, RSS]``."""
    done = subprocess.run([sys.executable, "-c", ALLOC, args.checkpoint or args.model,
                           args.image], capture_output=True, text=True, cwd=ROOT, check=True,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    steps = ast.literal_eval(done.stdout.strip().splitlines()[-1])
    for step, rss in steps:
        print(f"alloc: {step}: {rss} MiB", flush=True)
    return [list(s) for s in steps]


# ----------------------------------------------------------------------------- stop


def big_jpeg(megabytes: float) -> bytes:
    """A noise JPEG of about ``megabytes`` MB (quality 100), the size of a camera's raw-ish
    frame; decodable, under the service's pixel limit."""
    side = int((megabytes * 1e6 / 1.98) ** 0.5)  # ~1.98 bytes per noise pixel at quality 100
    rgb = np.random.default_rng(0).integers(0, 256, (side, side, 3), np.uint8)
    ok, data = cv2.imencode(".jpg", rgb, [cv2.IMWRITE_JPEG_QUALITY, 100])
    return data.tobytes()


async def stop_load(url: str, proc: subprocess.Popen, data: bytes, big: bytes,
                    after_s: float) -> dict:
    """16 clients of ``data`` and four uploads of ``big``; SIGTERM after ``after_s``; the
    outcome of every request by whether it was sent before the signal."""
    outcomes, stopped = [], {}

    async def one(session, body):
        t0 = time.monotonic()
        ok, why = await post_image(session, url, body)
        code = 200 if ok else (503 if "'status': 503" in why else why)
        outcomes.append({"sent_before_stop": t0 < stopped.get("at", float("inf")),
                         "outcome": code, "big": body is big})
        return ok

    async def client(session):
        while "at" not in stopped:
            await one(session, data)

    async with aiohttp.ClientSession(timeout=aiohttp.ClientTimeout(total=120)) as session:
        tasks = [asyncio.create_task(client(session)) for _ in range(16)]
        tasks += [asyncio.create_task(one(session, big)) for _ in range(4)]
        await asyncio.sleep(after_s)
        stopped["at"] = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        await asyncio.gather(*tasks)
    exit_code = await asyncio.to_thread(proc.wait, 120)
    return {"exit_s": round(time.monotonic() - stopped["at"], 2), "exit_code": exit_code,
            "outcomes": outcomes}


def stop_once(args, grace_s: float, data: bytes, big: bytes) -> dict:
    """SIGTERM under load, with four large uploads in flight (the issue's failure)."""
    proc, url, _ = start_service(args, extra=["--grace-s", str(grace_s)])
    run = asyncio.run(stop_load(url, proc, data, big, after_s=1.0))
    out = proc.stdout.read().splitlines()
    before = [o for o in run.pop("outcomes") if o["sent_before_stop"]]
    answered = [o for o in before if o["outcome"] in (200, 503)]
    print(f"stop, --grace-s {grace_s:g}: {len(answered)} of {len(before)} answered, exit "
          f"{run['exit_code']} after {run['exit_s']} s", flush=True)
    return {**run, "grace_s": grace_s, "big_upload_mb": round(len(big) / 1e6, 1),
            "sent_before_stop": len(before), "answered_200_or_503": len(answered),
            "answered_503": sum(o["outcome"] == 503 for o in before),
            "big_answered": sum(o["big"] and o["outcome"] == 200 for o in before),
            "unanswered_samples": [o["outcome"] for o in before if o not in answered][:3],
            "service_lines": out}


def stop_part(args) -> list[dict]:
    """:func:`stop_once` for each ``--grace-s`` value."""
    data, big = Path(args.image).read_bytes(), big_jpeg(args.big_mb)
    return [stop_once(args, float(g), data, big) for g in args.grace_s.split(",")]


# ----------------------------------------------------------------------------- sweep


def sweep_part(args, data: bytes) -> list[dict]:
    """The 16-client level on a service of each ``--max-batch-sweep`` value."""
    out = []
    for max_batch in (int(b) for b in args.max_batch_sweep.split(",")):
        proc, url, _ = start_service(args, extra=["--max-batch", str(max_batch)])
        try:
            level = measured_level(url, proc.pid, data, 16, args.seconds, args.requests)
        finally:
            stop_service(proc)
        out.append({"max_batch": max_batch, **level})
        print(f"--max-batch {max_batch}, 16 clients: {level['req_per_s']} req/s, p50 "
              f"{level['p50_ms']} ms", flush=True)
    return out


# ----------------------------------------------------------------------------- results


def run(args) -> dict:
    """The parts asked for; the JSON payload."""
    if args.quick:
        args.seconds, args.requests, args.in_process, args.soak = 6.0, 40, 10, 600
        args.big_mb = 8.0
    parts = set(args.parts.split(","))
    data = Path(args.image).read_bytes()
    payload = {"load_average_before": load_average(), "nproc": os.cpu_count()}
    if "table" in parts:
        payload["table"] = table_part(args, data)
    if "soak" in parts:
        payload["soak"] = soak_part(args, data)
    if "alloc" in parts:
        payload["alloc"] = alloc_part(args)
    if "stop" in parts:
        payload["stop"] = stop_part(args)
    if "sweep" in parts:
        payload["sweep"] = sweep_part(args, data)
    if "first" in parts:
        with tempfile.TemporaryDirectory(prefix="bench-serve-cache-") as cache:
            payload["first_call"] = first_call(args.checkpoint or args.model,
                                               Path(args.image), Path(cache), args.tta)
    payload.update(goals=goals(payload), load_average_after=load_average(),
                   machine=machine_info(),
                   bounds={"seconds": args.seconds, "requests": args.requests,
                           "rounds": args.rounds, "soak": args.soak, "soak_env": args.soak_env,
                           "baseline": args.baseline, "tta": args.tta})
    return payload


def merged(levels: list[dict]) -> dict[int, dict]:
    """Per client count, the rounds' levels pooled: requests, errors, req/s (mean), p50 /
    p99 (median over rounds)."""
    out = {}
    for clients in sorted({lv["clients"] for lv in levels}):
        same = [lv for lv in levels if lv["clients"] == clients]
        out[clients] = {"requests": sum(lv["requests"] for lv in same),
                        "errors": sum(lv["errors"] for lv in same),
                        "req_per_s": round(statistics.fmean(lv["req_per_s"] for lv in same), 2),
                        "p50_ms": statistics.median(lv["p50_ms"] for lv in same),
                        "p99_ms": statistics.median(lv["p99_ms"] for lv in same)}
    return out


def service_goals(local: dict, levels: list[dict]) -> dict:
    """The throughput and latency goals of one service's levels."""
    by = merged(levels)
    one, many = by.get(1), by.get(16)
    out = {"errors": sum(lv["errors"] for lv in levels)}
    if one:
        out["overhead_1_client"] = round(
            one["p50_ms"] / local["decode_and_predict"]["p50_ms"] - 1, 3)
        out["overhead_1_client_vs_predict_only"] = round(
            one["p50_ms"] / local["predict"]["p50_ms"] - 1, 3)
    if one and many:
        out["throughput_16_over_1"] = round(many["req_per_s"] / one["req_per_s"], 2)
        out["p99_over_p50_16"] = round(many["p99_ms"] / many["p50_ms"], 2)
    return out


def goals(payload: dict) -> dict:
    """The issue's goals, measured."""
    out = {}
    if "table" in payload:
        t = payload["table"]
        out.update(service_goals(t["in_process"], t["levels"]["this"]))
        if "baseline" in t["levels"]:
            out["baseline"] = service_goals(t["in_process"], t["levels"]["baseline"])
    if "soak" in payload:
        out["rss_slope_mib_per_1000"] = {str(lv["clients"]): lv["rss_slope_mib_per_1000"]
                                         for lv in payload["soak"]["levels"]}
    if "stop" in payload:
        out["stop"] = [{"grace_s": s["grace_s"],
                        "answered": f"{s['answered_200_or_503']}/{s['sent_before_stop']}",
                        "exit_s": s["exit_s"], "exit_code": s["exit_code"],
                        "within_grace_plus_2": s["exit_s"] <= s["grace_s"] + 2}
                       for s in payload["stop"]]
    if "first_call" in payload:
        out["second_process_first_grasps_s"] = payload["first_call"]["filled_cache"][
            "process_s"]
    return out


def table_rows(payload: dict) -> list[dict]:
    t = payload["table"]
    local = t["in_process"]
    rows = [{"service": f"in-process {name}", "clients": 1, "requests": v["calls"],
             "errors": 0, "req/s": round(1000 / v["mean_ms"], 2), "p50 ms": v["p50_ms"],
             "p99 ms": v["p99_ms"], "RSS MiB": "", "CPU ms/req": v["cpu_ms_per_call"],
             "cores": "", "batches": ""}
            for name, v in local.items()]
    for name in sorted(t["levels"], reverse=True):
        for lv in t["levels"][name]:
            rows.append({"service": name, "clients": lv["clients"], "requests": lv["requests"],
                         "errors": lv["errors"], "req/s": lv["req_per_s"],
                         "p50 ms": lv["p50_ms"], "p99 ms": lv["p99_ms"],
                         "RSS MiB": f"{lv['rss_before_mb']} -> {lv['rss_after_mb']}",
                         "CPU ms/req": lv["service_cpu_ms_per_request"],
                         "cores": lv["service_cores"],
                         "batches": " ".join(f"{k}x{v}" for k, v in lv["batches"].items())})
    return rows


def markdown(payload: dict) -> str:
    """The results as Markdown: the client table, the soak, the stop, the sweep, goals."""
    text = "# Service load, soak and stop on loopback\n\n"
    text += (f"{payload['nproc']} CPU cores; load average before "
             f"{payload['load_average_before']}, after {payload['load_average_after']}.\n\n")
    if "table" in payload:
        text += "## Clients\n\n" + markdown_table(
            table_rows(payload), ["service", "clients", "requests", "errors", "req/s",
                                  "p50 ms", "p99 ms", "RSS MiB", "CPU ms/req", "cores",
                                  "batches"]) + "\n"
    if "soak" in payload:
        rows = [{"clients": lv["clients"], "requests": lv["requests"], "errors": lv["errors"],
                 "req/s": lv["req_per_s"],
                 "RSS MiB": f"{lv['rss_before_mb']} -> {lv['rss_after_mb']}",
                 "after 1/10/100/500": " / ".join(str(v) for v in
                                                  lv["rss_after_requests"].values()),
                 "slope MiB/1000 after 500": lv["rss_slope_mib_per_1000"]}
                for lv in payload["soak"]["levels"]]
        text += (f"## Soak (RSS at start {payload['soak']['rss_start_mb']} MiB)\n\n"
                 + markdown_table(rows, list(rows[0])) + "\n")
        if "with_env" in payload["soak"]:
            w = payload["soak"]["with_env"]
            text += (f"With {w['env']}: RSS at start {w['rss_start_mb']} MiB, 16 clients "
                     f"{w['requests']} requests, {w['req_per_s']} req/s, RSS "
                     f"{w['rss_before_mb']} -> {w['rss_after_mb']} MiB, slope "
                     f"{w['rss_slope_mib_per_1000']} MiB/1000.\n\n")
    if "alloc" in payload:
        text += "## What the first batches allocate\n\n" + markdown_table(
            [{"step": a, "RSS MiB": b} for a, b in payload["alloc"]], ["step", "RSS MiB"]) + "\n"
    if "stop" in payload:
        text += "## SIGTERM under load\n\n"
        for s in payload["stop"]:
            text += (f"- 16 clients and four {s['big_upload_mb']} MB JPEG uploads, SIGTERM "
                     f"after 1 s, --grace-s {s['grace_s']:g}: {s['answered_200_or_503']} of "
                     f"{s['sent_before_stop']} requests sent before it answered "
                     f"({s['answered_503']} with 503; {s['big_answered']} of the 4 large "
                     f"ones 200), exit {s['exit_code']} after {s['exit_s']} s.\n")
        text += "\n"
    if "sweep" in payload:
        rows = [{"--max-batch": lv["max_batch"], "req/s": lv["req_per_s"],
                 "p50 ms": lv["p50_ms"], "p99 ms": lv["p99_ms"],
                 "CPU ms/req": lv["service_cpu_ms_per_request"], "cores": lv["service_cores"],
                 "batches": " ".join(f"{k}x{v}" for k, v in lv["batches"].items())}
                for lv in payload["sweep"]]
        text += "## --max-batch at 16 clients\n\n" + markdown_table(rows, list(rows[0])) + "\n"
    return text + f"Goals: {payload['goals']}\n"


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    payload = run(args)
    name = f"{args.name}_quick" if args.quick else args.name
    path = write_results(name, payload, markdown(payload), Path(args.out))
    print(markdown(payload))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
