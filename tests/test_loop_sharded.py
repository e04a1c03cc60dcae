"""Sharded training through the loop: on 4 virtual CPU devices with ``loop.fsdp=2`` (a 2 x 2
mesh: data parallel over 2, every parameter copy split FSDP-style over 2) the run logs the same
losses and gradient norms and ends with the same parameters as on 1 device, and the sharded
state checkpoints and resumes bit for bit. Tiny model (swin_test) on 64x64 shards of the
embedded sample, with the suite's tiny settings (tests/tiny.py): the one-device run is then the
program that test_loop compiled, read from the session's compile cache.

Tolerance: the sharded step sums the batch in another order (partial sums per device, then
all-reduce / reduce-scatter), so float32 results differ by rounding only; AdamW's first steps
(sign-like updates) amplify that in near-zero gradients. The gradient norm is the guard against
a wrong reduction (a sum instead of a mean over the data axis doubles it), which AdamW's
scale-free updates would hide in the parameters. Measured over 10 steps: 1.6e-7 relative on
the losses, 2.2e-7 relative on the gradient norms (0.46 to 0.83), 5.8e-7 absolute on the
parameters; the test allows 1e-4 on all three. The runs are 6 steps long (checkpoints at steps
4 and 6): a step on 4 virtual devices of a 2-core CPU takes seconds.

The 4-device run and its resume are one subprocess (this file run as a script:
``XLA_FLAGS=--xla_force_host_platform_device_count=4`` must be set before jax is imported; the
resume is a new run in that process, which reads the step-4 checkpoint from disk, on the
programs the first compiled); the 1-device run is the same function in the test process, whose
one CPU device it uses, while the 4-device run compiles."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from jax.sharding import PartitionSpec
from tiny import TINY_QUIET

from graspformer_jax import configs as C
from graspformer_jax.data.prepare import prepare_cornell
from graspformer_jax.data.readers.cornell import EMBEDDED_CORNELL
from graspformer_jax.training import loop
from graspformer_jax.training.logging import read_jsonl

REPO = Path(__file__).resolve().parents[1]
RTOL = 1e-4
PARAM_ATOL = 1e-4
RUN = [*TINY_QUIET, "loop.steps=6"]  # TINY's program (the run's length does not enter it)


def run_and_report(shards: str, workdir: str, overrides: list[str], resume: bool,
                   params_file: str = "final_params.npz") -> dict:
    """Train the default recipe with ``overrides`` on ``shards`` in ``workdir`` on every device
    of this process; save the final parameters beside it (``params_file``) and return what the
    test compares."""
    cfg = C.build_config("default", [*overrides, f"data.shards={shards}"])
    run = loop.setup(cfg, workdir, resume=resume, log=lambda t: None)
    try:
        loop.run_steps(run)
    finally:
        run.close()
    specs = sorted({str(x.sharding.spec) for x in jax.tree.leaves(run.state.params)})
    flat = jax.tree_util.tree_flatten_with_path(jax.device_get(run.state.params))[0]
    np.savez(f"{workdir}/{params_file}",
             **{jax.tree_util.keystr(k): np.asarray(v) for k, v in flat})
    result = loop.finish(run)
    train = [r for r in read_jsonl(f"{result.workdir}/metrics.jsonl") if r["kind"] == "train"]
    return {"devices": jax.device_count(), "steps": result.steps,
            "losses": [r["loss"] for r in train], "grad_norms": [r["grad_norm"] for r in train],
            "param_specs": specs, "val_accuracy": result.val_accuracy}


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    out = tmp_path_factory.mktemp("shards")
    prepare_cornell(EMBEDDED_CORNELL, out, size=64, rotations=1, val_fraction=0.2, seed=0,
                    progress=False)
    return out


def _start(shards: Path, workdir: Path, overrides) -> subprocess.Popen:
    """:func:`run_then_resume` on 4 forced CPU devices, in a subprocess (this file as a
    script)."""
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(REPO),
           "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} "
                        "--xla_force_host_platform_device_count=4"}
    for name in ("GRASPFORMER_COORDINATOR", "GRASPFORMER_NUM_PROCESSES",
                 "GRASPFORMER_PROCESS_ID", "GRASPFORMER_AUTO_DISTRIBUTED"):
        env.pop(name, None)
    return subprocess.Popen(
        [sys.executable, __file__, str(shards), str(workdir), json.dumps(list(overrides))],
        cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def run_then_resume(shards: str, workdir: str, overrides: list[str]) -> dict:
    """The run, then (its last checkpoint removed) a resumed run from the one before: both
    reports, ``{"run": ..., "resumed": ...}``."""
    first = run_and_report(shards, workdir, overrides, False)
    last = max(int(p.name) for p in (Path(workdir) / "checkpoints").iterdir() if p.name.isdigit())
    shutil.rmtree(Path(workdir) / "checkpoints" / str(last))
    resumed = run_and_report(shards, workdir, overrides, True, "resumed_params.npz")
    return {"run": first, "resumed": resumed}


def _finish(proc: subprocess.Popen) -> dict:
    try:
        stdout, stderr = proc.communicate(timeout=600)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, stdout + stderr
    line = [x for x in stdout.splitlines() if x.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT "):])


def test_fsdp_on_four_devices_matches_one_device_and_resumes(tmp_path, shards):
    # The 4-device run compiles its own program in a subprocess while this process trains on
    # one device (TINY's program, compiled by the suite's earlier runs).
    started = _start(shards, tmp_path / "four", [*RUN, "loop.fsdp=2"])
    try:
        one = run_and_report(str(shards), str(tmp_path / "one"), RUN, False)
    except BaseException:
        started.kill()
        started.wait()
        raise
    reports = _finish(started)
    four = reports["run"]
    assert (one["devices"], four["devices"]) == (1, 4)
    assert one["steps"] == four["steps"] == 6
    assert len(four["losses"]) == 6 and np.all(np.isfinite(four["losses"]))
    np.testing.assert_allclose(four["losses"], one["losses"], rtol=RTOL)
    np.testing.assert_allclose(four["grad_norms"], one["grad_norms"], rtol=RTOL)
    assert min(one["grad_norms"]) > 1e-3  # norms that could show a factor of 2
    assert one["param_specs"] == [str(PartitionSpec())]  # one device: nothing split
    assert any("fsdp" in spec for spec in four["param_specs"])  # FSDP really split the state
    p1 = np.load(tmp_path / "one" / "final_params.npz")
    p4 = np.load(tmp_path / "four" / "final_params.npz")
    assert p1.files == p4.files
    diff = max(float(np.max(np.abs(p1[k] - p4[k]))) for k in p1.files)
    assert diff < PARAM_ATOL, f"largest parameter difference {diff}"
    # The parameters moved: a constant loss would match trivially.
    assert len(set(one["losses"])) > 1

    # Resumed from the sharded checkpoint of step 4 (restored into the FSDP layout) after the
    # step-6 one was removed, on 4 devices: steps 5 and 6 are retrained and log the same losses
    # and end with the same parameters bit for bit (same devices, same batches, same keys).
    resumed = reports["resumed"]
    assert resumed["steps"] == 6
    np.testing.assert_array_equal(resumed["losses"], four["losses"])
    again = np.load(tmp_path / "four" / "resumed_params.npz")
    for k in p4.files:
        np.testing.assert_array_equal(again[k], p4[k], err_msg=k)


if __name__ == "__main__":  # the 4-device run and its resume: SHARDS WORKDIR OVERRIDES_JSON
    print("RESULT " + json.dumps(run_then_resume(sys.argv[1], sys.argv[2],
                                                 json.loads(sys.argv[3]))))
