"""What machine and libraries ran a job: CPU model and vector units, core count, accelerator
backend, library versions and XLA flags.

The same code, seed and data train to different parameters on another CPU type or library
version (XLA orders float arithmetic for the vector units it finds), which on 70 images moves
a cross-validation fold as much as another training seed does (docs/accuracy.md). Every
training run therefore records the machine of each of its starts (``machines.json`` in its
work directory), and a comparison of runs can say whether they ran on the same kind of machine.
"""

from __future__ import annotations

import datetime as dt
import importlib.metadata
import json
import os
import platform
from collections.abc import Sequence
from pathlib import Path

from graspformer_jax.errors import GraspformerError
from graspformer_jax.fileio import atomic_write_text

# Distributions whose versions change what is computed: the compiler, the model and optimiser
# libraries, and what reads and warps the images.
LIBRARIES = ("jax", "jaxlib", "flax", "optax", "numpy", "opencv-python-headless", "shapely")
# Vector extensions that change XLA's CPU code, widest first (the first one present is named).
VECTOR_UNITS = ("avx512f", "avx2", "avx", "sse4_2", "neon", "asimd")
START_KEYS = ("started", "resumed")  # what differs between starts on one machine


class MachineRecordError(GraspformerError, ValueError):
    """A run's ``machines.json`` that is not a JSON list of machine records."""


def cpu_from_cpuinfo(text: str) -> dict:
    """``{"model", "vendor", "family", "model_number", "vector"}`` from /proc/cpuinfo's text
    (its first processor block; missing fields are None). ``vector`` is the widest of
    :data:`VECTOR_UNITS` among its flags."""
    fields: dict[str, str] = {}
    for line in text.splitlines():
        if not line.strip():
            if fields:
                break
            continue
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())
    flags = set((fields.get("flags") or fields.get("Features") or "").split())
    return {"model": fields.get("model name"), "vendor": fields.get("vendor_id"),
            "family": fields.get("cpu family"), "model_number": fields.get("model"),
            "vector": next((v for v in VECTOR_UNITS if v in flags), None)}


def library_versions(names: Sequence[str] = LIBRARIES) -> dict[str, str | None]:
    """The installed version of each distribution (None when it is not installed)."""
    versions = {}
    for name in names:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = None
    return versions


def machine_record() -> dict:
    """This process's machine: ``{"cpu": cpu_from_cpuinfo(...), "cpu_count", "python",
    "backend", "libraries", "xla_flags"}``."""
    try:
        cpu = cpu_from_cpuinfo(Path("/proc/cpuinfo").read_text())
    except OSError:
        cpu = {"model": platform.processor() or None, "vendor": None, "family": None,
               "model_number": None, "vector": None}
    import jax  # late: the record is also made by tools that need no accelerator set up

    return {"cpu": cpu, "cpu_count": os.cpu_count(), "python": platform.python_version(),
            "backend": jax.default_backend(),
            "libraries": library_versions(), "xla_flags": os.environ.get("XLA_FLAGS")}


def machine_label(record: dict) -> str:
    """One line naming a machine record: ``AMD EPYC (family 25, model 17, avx512f), 2 cores,
    cpu; jax 0.10.2, numpy 2.4.6, opencv 5.1.0.95`` (then ``; XLA_FLAGS=...`` when set: a
    flag such as ``--xla_cpu_max_isa=AVX2`` changes the code as another CPU would)."""
    cpu = record.get("cpu") or {}
    detail = ", ".join(str(x) for x in (
        cpu.get("family") and f"family {cpu['family']}",
        cpu.get("model_number") and f"model {cpu['model_number']}", cpu.get("vector")) if x)
    libraries = record.get("libraries") or {}
    versions = ", ".join(f"{short} {libraries.get(name)}" for short, name in (
        ("jax", "jax"), ("numpy", "numpy"), ("opencv", "opencv-python-headless")))
    return (f"{cpu.get('model') or 'unknown CPU'}{f' ({detail})' if detail else ''}, "
            f"{record.get('cpu_count')} cores, {record.get('backend')}; {versions}"
            + (f"; XLA_FLAGS={record['xla_flags']}" if record.get("xla_flags") else ""))


def distinct_machines(starts: Sequence[dict]) -> list[dict]:
    """The different machines among a run's start records, in order of first use (a start's
    time and resume flag are not part of its machine)."""
    seen: list[dict] = []
    for start in starts:
        machine = {k: v for k, v in start.items() if k not in START_KEYS}
        if machine not in seen:
            seen.append(machine)
    return seen


def _read_starts(path: Path) -> list[dict]:
    """The start records of ``path`` (a JSON list); MachineRecordError naming it otherwise."""
    try:
        starts = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        starts = err
    if not isinstance(starts, list):
        raise MachineRecordError(f"{path}: not a JSON list of machine records ({starts}); "
                                 "remove it to resume without the earlier starts' record")
    return starts


def machines_of(path: str | Path) -> list[dict]:
    """:func:`distinct_machines` of the start records in ``path`` ([] when it does not exist:
    a run from before machines were recorded)."""
    path = Path(path)
    return distinct_machines(_read_starts(path)) if path.is_file() else []


def machines_by_label(runs: dict[str, Sequence[dict]]) -> dict[str, list[str]]:
    """``{machine label: [run names]}`` from ``{run name: its machines}``, in order of first
    use (what a report prints to say which runs shared a kind of machine)."""
    out: dict[str, list[str]] = {}
    for name, machines in runs.items():
        for machine in machines:
            out.setdefault(machine_label(machine), []).append(name)
    return out


def record_start(path: str | Path, *, resumed: bool) -> list[dict]:
    """Add this process's machine to the start records of ``path`` (a JSON list, started
    afresh unless ``resumed``), written atomically; returns all records."""
    path = Path(path)
    starts = _read_starts(path) if resumed and path.exists() else []
    now = dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")
    starts.append({"started": now, "resumed": resumed, **machine_record()})
    atomic_write_text(path, json.dumps(starts, indent=1) + "\n")
    return starts
