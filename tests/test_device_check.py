"""benchmarks/device_check.py: the CPU smoke run writes every part and the full table, a run
that runs out of time still writes what it has, and the summaries compute what they say."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCHMARKS))

import device_check  # noqa: E402


def _check(tmp_path, *args, timeout=1500):
    proc = subprocess.run([sys.executable, str(BENCHMARKS / "device_check.py"), "--smoke",
                           "--out", str(tmp_path), *args], capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return json.loads((tmp_path / "device_check.json").read_text())


def _numbers(node):
    if isinstance(node, bool):
        return
    if isinstance(node, (int, float)):
        yield node
    elif isinstance(node, dict):
        for value in node.values():
            yield from _numbers(value)
    elif isinstance(node, list):
        for value in node:
            yield from _numbers(value)


@pytest.mark.slow
def test_smoke_run_measures_every_part(tmp_path):
    result = _check(tmp_path)
    parts = result["parts"]
    assert result["complete"] and result["smoke"] and set(parts) == set(device_check.PARTS)
    for name, part in parts.items():
        if name == "timm" and part["status"] == "skipped":  # no torch / timm in this venv
            assert "torch" in part["reason"] or "timm" in part["reason"]
            continue
        assert part["status"] == "ok", (name, part.get("error"), part.get("traceback"))
    assert all(math.isfinite(v) for v in _numbers(parts))
    assert parts["matmul"]["bfloat16"]["tflops"] > 0 and parts["matmul"]["float32"]["tflops"] > 0
    for dtype in ("bfloat16", "float32"):
        step = parts[f"train_{dtype}"]
        assert step["loss_finite"] and step["images_per_s"] > 0 and step["compile_s"] > 0
        assert step["xla_tflop_per_step"] > 0 and step["mfu"] > 0
        assert step["planned_bytes"]["temp"] > 0
    bundle = parts["bundle"]
    assert 0 < bundle["device_b1"]["median_ms"] <= bundle["device_b1"]["p99_ms"]
    assert bundle["device_b1"]["fps"] == pytest.approx(1e3 / bundle["device_b1"]["median_ms"])
    assert bundle["device_b32"]["images_per_s"] > 0 and bundle["verification_max_abs_diff"] < 1e-3
    run = parts["paper_run"]
    assert run["steps"] == device_check.SMOKE.paper_min_steps  # not filling its budget
    assert run["all_finite"] and run["diverged"] is None
    assert 0.0 <= run["evaluation"]["accuracy"] <= 1.0
    assert len(result["goals"]) == len(device_check.GOALS)
    table = (tmp_path / "device_check.md").read_text()
    for _, _, label in device_check.ROWS:
        assert label in table


def test_a_run_out_of_time_writes_what_it_has(tmp_path):
    """The watchdog ends a run at its budget, inside a part that does not return (as a long
    compile), with the parts done so far written and the interrupted one marked."""
    code = f"""
import sys, time
sys.path.insert(0, {str(BENCHMARKS)!r})
import dataclasses
from pathlib import Path
import device_check as d
check = d.Check(dataclasses.replace(d.SMOKE, total_s=6.0), Path({str(tmp_path)!r}), True, "")
d.start_watchdog(check)
check.run("environment", lambda check, budget: {{"backend": "test"}})
check.run("matmul", lambda check, budget: time.sleep(120) or {{}})
print("not reached")
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 0 and "not reached" not in proc.stdout, proc.stderr[-2000:]
    result = json.loads((tmp_path / "device_check.json").read_text())
    parts = result["parts"]
    assert not result["complete"] and "'matmul'" in result["stopped"]
    assert parts["environment"]["status"] == "ok"
    assert parts["matmul"]["status"] == "stopped"
    assert "Stopped early" in (tmp_path / "device_check.md").read_text()


def test_loss_summary_and_goals():
    summary = device_check.loss_summary([4.0, 3.0, 2.0, 1.0, 0.5] * 2 + [0.25] * 10)
    assert summary["loss_first"] == pytest.approx(3.5) and summary["loss_last"] == 0.25
    assert summary["loss_fell"] and summary["all_finite"]
    assert not device_check.loss_summary([1.0, float("nan")])["all_finite"]

    class Fake:
        results = {"parts": {"train_bfloat16": {"mfu": 0.45},
                             "bundle": {"device_b1": {"median_ms": 2.5}}},
                   "ratios": {"train_b64_bf16": 1.2}}

        def figure(self, path):
            return device_check.Check.figure(self, path)

    met = {g["figure"]: g["met"] for g in device_check.goals(Fake())}
    assert met == {"train_bfloat16.mfu": True, "bundle.device_b1.median_ms": False,
                   "ratios.train_b64_bf16": True, "ratios.forward_b1": None}
