"""Data-parallel training: ``loop.train`` on 2 virtual CPU devices logs the same losses as on 1
device (within rtol 1e-4: the gradient all-reduce sums in another order), and the sharded
state checkpoints and resumes. Tiny model (swin_test) on 64x64 shards of the embedded sample.

Each run is a subprocess: ``XLA_FLAGS=--xla_force_host_platform_device_count=N`` must be set
before jax is imported."""

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from graspformer_jax.data.prepare import prepare_cornell
from graspformer_jax.data.readers.cornell import EMBEDDED_CORNELL

REPO = Path(__file__).resolve().parents[1]
TINY = [
    "model=swin_test", "data.image_size=64", "data.batch_size=4", "data.eval_batch_size=4",
    "loop.steps=4", "loop.log_every=1", "loop.eval_every=4", "loop.checkpoint_every=2",
    "loop.eval_candidates=20", "optim.warmup_steps=2", "loop.tensorboard=false",
]
RTOL = 1e-4

SCRIPT = textwrap.dedent("""
    import json, sys
    import jax
    from graspformer_jax import configs as C
    from graspformer_jax.training import loop
    from graspformer_jax.training.logging import read_jsonl

    shards, workdir, overrides, resume = sys.argv[1], sys.argv[2], json.loads(sys.argv[3]), \\
        sys.argv[4] == "1"
    cfg = C.build_config("default", overrides + [f"data.shards={shards}"])
    result = loop.train(cfg, workdir, resume=resume, log=lambda t: None)
    train = [r for r in read_jsonl(result.workdir + "/metrics.jsonl") if r["kind"] == "train"]
    print("RESULT " + json.dumps({"devices": jax.device_count(), "steps": result.steps,
                                  "losses": [r["loss"] for r in train],
                                  "val_accuracy": result.val_accuracy}))
""")


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    out = tmp_path_factory.mktemp("shards")
    prepare_cornell(EMBEDDED_CORNELL, out, size=64, rotations=1, val_fraction=0.2, seed=0,
                    progress=False)
    return out


def _run(devices: int, shards: Path, workdir: Path, overrides=TINY, resume=False) -> dict:
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(REPO),
           "XLA_FLAGS": f"--xla_force_host_platform_device_count={devices}"}
    for name in ("GRASPFORMER_COORDINATOR", "GRASPFORMER_NUM_PROCESSES",
                 "GRASPFORMER_PROCESS_ID", "GRASPFORMER_AUTO_DISTRIBUTED"):
        env.pop(name, None)
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(shards), str(workdir), json.dumps(list(overrides)),
         "1" if resume else "0"],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    line = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT "):])


def test_two_devices_match_one_device_and_resume(tmp_path, shards):
    one = _run(1, shards, tmp_path / "one")
    two = _run(2, shards, tmp_path / "two")
    assert (one["devices"], two["devices"]) == (1, 2)
    assert one["steps"] == two["steps"] == 4
    assert len(two["losses"]) == 4 and np.all(np.isfinite(two["losses"]))
    np.testing.assert_allclose(two["losses"], one["losses"], rtol=RTOL)
    # The parameters moved: a constant loss would match trivially.
    assert len(set(one["losses"])) > 1

    # Resume from the sharded checkpoint of step 2 (restored into the sharded layout): drop
    # the step-4 checkpoint, resume on 2 devices; steps 3-4 are retrained and log the same
    # losses bit for bit (same devices, same batches, same keys).
    shutil.rmtree(tmp_path / "two" / "checkpoints" / "4")
    resumed = _run(2, shards, tmp_path / "two", resume=True)
    assert resumed["steps"] == 4
    np.testing.assert_array_equal(resumed["losses"], two["losses"])
