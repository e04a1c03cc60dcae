"""Alternating timing across processes: one worker per framework, one driver that takes turns.

Why processes: JAX and PyTorch each want the machine's cores and their own thread pools, and
their runtimes should not share an interpreter. Why alternation: on a shared machine the
available CPU changes from second to second, so a ratio is only meaningful when both sides are
timed in the same minute. The driver asks each worker in turn to run ONE timed call of a case
(while the other workers block on their pipes, idle), pausing ``gap_s`` between turns so that
spin-waiting worker threads of the previous turn (OpenMP, Eigen) have gone to sleep.

Protocol (JSON lines; the worker's stdout carries only replies, its logs go to stderr):

* ``{"cmd": "setup", "case": NAME}`` -> ``{"ok": true, "setup_s": .., "compile_s": .., ...}``
  (build, compile, two warm-up calls);
* ``{"cmd": "time", "case": NAME, "calls": k}`` -> ``{"ok": true, "times_s": [...],
  "cpu_s": [...]}`` (wall seconds and the process's CPU seconds of each call);
* ``{"cmd": "info"}`` -> versions and threads; ``{"cmd": "quit"}``.

Errors come back as ``{"ok": false, "error": "..."}`` so that one failing case (e.g. torch.compile
on a CPU without a compiler) does not end the run.

This module is pure standard library: both the project's venv and the torch venv import it.
"""

from __future__ import annotations

import contextlib
import json
import os
import resource
import subprocess
import sys
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any


@dataclass
class Case:
    """A prepared benchmark case: ``call()`` runs one blocking call; ``meta`` goes to the JSON."""

    call: Callable[[], Any]
    meta: dict = field(default_factory=dict)


def serve(builders: dict[str, Callable[[], Case]], info: Callable[[], dict]) -> None:
    """Worker main loop: read commands from stdin, answer on stdout (one JSON line each)."""
    out = sys.stdout
    sys.stdout = sys.stderr  # stray prints must not corrupt the protocol
    cases: dict[str, Case] = {}
    for line in sys.stdin:
        request = json.loads(line)
        try:
            reply = _handle(request, builders, cases, info)
        except Exception as err:  # reported to the driver, which records and goes on
            traceback.print_exc()
            reply = {"ok": False, "error": f"{type(err).__name__}: {err}"[:2000]}
        out.write(json.dumps(reply) + "\n")
        out.flush()
        if request["cmd"] == "quit":
            return


def _handle(request: dict, builders, cases: dict, info) -> dict:
    cmd = request["cmd"]
    if cmd == "info":
        return {"ok": True, **info()}
    if cmd == "quit":
        return {"ok": True}
    name = request["case"]
    if cmd == "setup":
        if name not in builders:
            raise KeyError(f"unknown case {name!r}; known: {sorted(builders)}")
        start = time.perf_counter()
        case = builders[name]()
        case.meta["setup_s"] = time.perf_counter() - start
        for _ in range(2):
            case.call()
        cases[name] = case
        return {"ok": True, **case.meta}
    if cmd == "time":
        case = cases[name]
        times, cpu = [], []
        for _ in range(int(request.get("calls", 1))):
            start, start_cpu = time.perf_counter(), _process_cpu_s()
            case.call()
            times.append(time.perf_counter() - start)
            cpu.append(_process_cpu_s() - start_cpu)
        return {"ok": True, "times_s": times, "cpu_s": cpu}
    raise ValueError(f"unknown command {cmd!r}")


def _process_cpu_s() -> float:
    """User + system CPU seconds of this process (all threads). Less sensitive than wall time
    to other jobs on the machine, though spin-waiting threads (OpenMP) inflate it."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


class Worker:
    """Driver-side handle of one worker process."""

    def __init__(self, label: str, command: list[str], env: dict | None = None,
                 log_path: str | None = None):
        self.label = label
        self.command = command
        self.log = open(log_path, "w") if log_path else subprocess.DEVNULL  # noqa: SIM115
        self.proc = subprocess.Popen(command, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=self.log, text=True, env={**os.environ, **(env or {})})

    def ask(self, **request) -> dict:
        self.proc.stdin.write(json.dumps(request) + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"worker {self.label} ({' '.join(self.command)}) died; see its log")
        return json.loads(line)

    def close(self) -> None:
        with contextlib.suppress(RuntimeError, BrokenPipeError, OSError):
            self.ask(cmd="quit")
        self.proc.wait(timeout=60)
        if self.log is not subprocess.DEVNULL:
            self.log.close()


def thread_env(threads: int) -> dict:
    """Environment variables that pin both frameworks' thread pools to ``threads``."""
    n = str(threads)
    return {"OMP_NUM_THREADS": n, "MKL_NUM_THREADS": n, "OPENBLAS_NUM_THREADS": n}
