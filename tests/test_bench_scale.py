"""benchmarks/bench_scale.py at a tiny size: synthetic sources in the real layouts, data_prep
with 1 and 2 workers giving the same bytes, iterator shares disjoint and complete, and the
projection and disk arithmetic."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCHMARKS))

import bench_scale  # noqa: E402
import synthetic_data  # noqa: E402


def test_synthetic_sources_read_as_the_real_formats(tmp_path):
    from graspformer_jax.data.readers import cornell, vmrd

    synthetic_data.make_cornell(tmp_path / "c", 3, progress=False)
    synthetic_data.make_vmrd(tmp_path / "v", 2, 1, progress=False)
    stems = cornell.find_cornell_stems(tmp_path / "c")
    assert [s.name for s in stems] == ["pcd0100", "pcd0101", "pcd0102"]
    sample = cornell.read_cornell_sample(stems[0], strict=True)
    assert sample.image.shape == (480, 640, 3) and len(sample.grasps) >= 3
    assert sample.negatives is not None and len(sample.negatives) >= 1
    assert vmrd.read_image_set(tmp_path / "v", "test") and len(
        vmrd.read_image_set(tmp_path / "v", "trainval")) == 2
    scene = vmrd.read_vmrd_sample(tmp_path / "v", "00001", strict=True)
    assert scene.image.shape == (780, 1040, 3) and 2 <= len(scene.boxes) <= 5
    assert set(scene.instances) <= set(scene.box_instances)
    assert all(0 <= c < len(vmrd.VMRD_CLASSES) for c in scene.classes)


@pytest.mark.slow
def test_tiny_rehearsal(tmp_path):
    out = tmp_path / "results"
    proc = subprocess.run(
        [sys.executable, str(BENCHMARKS / "bench_scale.py"), "--images", "6", "--no-projection",
         "--batches", "1", "--work", str(tmp_path / "work"), "--out", str(out)],
        capture_output=True, text=True, timeout=1500, env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    result = json.loads((out / "scale_quick.json").read_text())
    assert result["identical"] == {"cornell": True, "vmrd": True}
    prep = {(r["dataset"], r["workers"], r["rotations"]): r for r in result["prepare"]}
    assert set(prep) == {(d, w, r) for d in ("cornell", "vmrd") for w, r in
                         ((1, 18), (2, 18), (2, 1))}
    assert prep["vmrd", 2, 18]["samples"] > 10 * prep["vmrd", 2, 1]["samples"]
    shares = [r for r in result["iterator"] if r["setting"].startswith("2 processes")]
    assert len(shares) == 2 and all(r["disjoint"] and r["complete"] for r in shares)
    rates = [r["samples_per_s"] for r in result["iterator"] if "samples_per_s" in r]
    assert len(rates) == 6 and all(r > 0 for r in rates)
    jacquard = {r["rotations_stored"]: r["gib"] for r in result["disk"]
                if r["dataset"] == "jacquard"}
    assert jacquard[18] == pytest.approx(jacquard[1] * (0.8 * 18 + 0.2), rel=0.05)
    assert "Projection" in (out / "scale_quick.md").read_text()


def test_projection_counts_cores():
    rows = bench_scale.projection(
        [{"dataset": "x", "setting": "s", "samples_per_s": 500.0},
         {"dataset": "x", "setting": "2 processes", "disjoint": True}],
        {"images_per_s": 2000.0, "source": "test"})
    assert len(rows) == 1
    assert rows[0]["cores_per_h100"] == 4.0 and rows[0]["cores_per_h100_x3"] == 12.0
    assert rows[0]["cores_per_8_chip_host_x3"] == 96.0


def test_disk_table_scales_measured_bytes():
    rows = bench_scale.disk_table([{"dataset": "cornell", "workers": 2, "rotations": 18,
                                    "disk_bytes": 1000 * 150_000, "samples": 1000}])
    jacquard = next(r for r in rows if r["dataset"] == "jacquard")
    assert jacquard["samples"] == int(0.8 * 54_000 * 18 + 0.2 * 54_000)
    assert jacquard["gib"] == pytest.approx(jacquard["samples"] * 150_000 / 2**30)
