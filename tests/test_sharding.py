"""Data-parallel and FSDP sharding of the train step (graspformer_jax/training/sharding.py).

The 4-device comparison needs ``XLA_FLAGS=--xla_force_host_platform_device_count=4`` before jax
is imported, which other test modules in the same pytest process have already done, so it runs
this file as a script in a subprocess (``python tests/test_sharding.py worker OUT.json``).

Tolerance of "same loss and parameters": a sharded step reduces the batch in a different order
(per-device partial sums, then an all-reduce), so float32 results differ by rounding only:
losses within 1e-6 relative, parameters within 1e-6 absolute + 1e-5 relative after three SGD
steps (measured: 1.5e-8 at most, while the steps move the weights by up to 7e-2). SGD rather
than AdamW because Adam's first step is sign(grad) * lr, blind to a wrong gradient scale (a sum
instead of a mean over devices) and amplifying rounding in near-zero gradients.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
S = 64  # image side of the tiny test batch
GLOBAL_BATCH = 8
STEPS = 3
LOSS_RTOL = 1e-6
PARAM_ATOL = 1e-6
PARAM_RTOL = 1e-5


def make_batch(seed: int = 0, b: int = GLOBAL_BATCH, g: int = 4) -> dict:
    """A deterministic iterator-style batch of random images and grasps."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(12, S - 12, (b, g, 2))
    wh = rng.uniform(10, 30, (b, g, 2))
    th = rng.uniform(-1.5, 1.5, (b, g, 1))
    return {
        "image": rng.integers(0, 256, (b, S, S, 3), dtype=np.uint8),
        "grasps": np.concatenate([xy, wh, th], -1).astype(np.float32),
        "count": rng.integers(1, g + 1, (b,)).astype(np.int32),
        "classes": np.zeros((b, g), np.int32),
        "instances": np.zeros((b, g), np.int32),
        "valid": np.ones((b,), bool),
    }


def build_training(model_name: str = "swin_test"):
    """(model, tx, train_step, fresh-state factory) of the project's own training code."""
    import jax

    from graspformer_jax.configs import ObjectiveConfig, OptimConfig, detector_config
    from graspformer_jax.models.detector import GraspDetector
    from graspformer_jax.training.optim import make_optimizer
    from graspformer_jax.training.state import create_train_state
    from graspformer_jax.training.step import make_train_step

    model = GraspDetector(detector_config(model_name))
    optim = OptimConfig(name="sgd", lr=0.05, momentum=0.9, weight_decay=1e-4,
                        schedule="constant")
    tx = make_optimizer(optim, steps_per_epoch=1, total_steps=100)
    step = make_train_step(model, tx, ObjectiveConfig(level_assignment="all"))

    def host_state():
        """The initial state as NumPy arrays (jitted init: eager Flax init is slow)."""
        init = jax.jit(lambda: create_train_state(model, tx, jax.random.PRNGKey(0), S))
        return jax.tree.map(np.asarray, init())

    return model, tx, step, host_state


def run_sharded(step, initial_state, mesh, batches):
    """Train ``len(batches)`` steps on ``mesh`` (FSDP when its "fsdp" axis is longer than 1)
    from the host ``initial_state``; returns (losses, params as NumPy, final state)."""
    import jax

    from graspformer_jax.training import sharding

    shardings = sharding.state_shardings(initial_state, mesh)
    state = jax.device_put(initial_state, shardings)
    sharded_step = sharding.shard_train_step(step, mesh, shardings)
    losses = []
    start = time.perf_counter()
    for i, batch in enumerate(batches):
        global_batch = sharding.global_batch_from_process_local(batch, mesh)
        state, metrics = sharded_step(state, global_batch, jax.random.PRNGKey(100 + i))
        losses.append(float(metrics["loss"]))
        if i == 0:
            print(f"{mesh.shape}: first step {time.perf_counter() - start:.1f} s", flush=True)
    return losses, jax.tree.map(np.asarray, state.params), state


MODES = {  # name: fsdp_size, or None for a one-device mesh
    "one_device": None,
    "fsdp_2x2": 2,  # data parallel over 2 and FSDP over 2: both axes' reductions at once
}


def worker(mode: str, out_prefix: str) -> None:
    """Train STEPS steps in one MODES configuration; write losses/specs (JSON) and params (npz)."""
    import jax

    from graspformer_jax.training import sharding

    assert jax.device_count() == 4, jax.devices()
    fsdp_size = MODES[mode]
    if fsdp_size is None:
        mesh = sharding.make_mesh(devices=jax.devices()[:1])
    else:
        mesh = sharding.make_mesh(fsdp_size=fsdp_size)
    _, _, step, host_state = build_training()
    batches = [make_batch(seed) for seed in range(STEPS)]
    start = time.perf_counter()
    initial = host_state()
    print(f"init {time.perf_counter() - start:.1f} s", flush=True)
    losses, params, state = run_sharded(step, initial, mesh, batches)
    initial = initial.params
    moved = max(jax.tree.leaves(jax.tree.map(lambda a, b: float(np.max(np.abs(a - b))),
                                             params, initial)))
    specs = sorted({str(leaf.sharding.spec) for leaf in jax.tree.leaves(state.params)})
    flat = {jax.tree_util.keystr(path): leaf
            for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]}
    np.savez(out_prefix + ".npz", **flat)
    Path(out_prefix + ".json").write_text(json.dumps(
        {"losses": losses, "param_specs": specs, "mesh_shape": dict(mesh.shape),
         "params_moved": moved}))


def _start_worker(mode: str, out_prefix: Path) -> subprocess.Popen:
    env = {**os.environ, "JAX_PLATFORMS": "cpu",
           "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} "
                        "--xla_force_host_platform_device_count=4",
           "PYTHONPATH": f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    return subprocess.Popen([sys.executable, __file__, "worker", mode, str(out_prefix)],
                            env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)


def test_four_devices_match_one_device(tmp_path):
    # The configurations compile independently: run them side by side. The 2 x 2 mesh
    # reduces over the "data" axis as a replicated data-parallel mesh does; the replicated
    # layout itself is checked below (no FSDP axis: PartitionSpec()) and trained over two
    # processes by test_distributed.
    procs = {mode: _start_worker(mode, tmp_path / mode) for mode in MODES}
    try:
        for mode, proc in procs.items():
            output, _ = proc.communicate(timeout=420)
            assert proc.returncode == 0, (mode, output[-4000:])
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    report = {mode: json.loads((tmp_path / f"{mode}.json").read_text()) for mode in MODES}
    params = {mode: dict(np.load(tmp_path / f"{mode}.npz")) for mode in MODES}
    ref, ref_params = report["one_device"], params["one_device"]
    assert ref["params_moved"] > 1e-3  # the steps did train (else equality would be empty)
    assert np.all(np.isfinite(ref["losses"]))
    mode = "fsdp_2x2"
    np.testing.assert_allclose(report[mode]["losses"], ref["losses"], rtol=LOSS_RTOL)
    assert params[mode].keys() == ref_params.keys()
    for name, value in params[mode].items():
        np.testing.assert_allclose(value, ref_params[name], rtol=PARAM_RTOL, atol=PARAM_ATOL,
                                   err_msg=f"{mode} {name}")
    # FSDP really split the large kernels over the "fsdp" axis.
    assert any("fsdp" in spec for spec in report["fsdp_2x2"]["param_specs"])
    assert report["fsdp_2x2"]["mesh_shape"] == {"data": 2, "fsdp": 2}


# ------------------------------------------------------------------------------------------
# In-process unit tests (one CPU device is enough)
# ------------------------------------------------------------------------------------------


def test_fsdp_partition_spec_picks_largest_divisible_axis():
    from jax.sharding import PartitionSpec as P

    from graspformer_jax.training.sharding import fsdp_partition_spec

    assert fsdp_partition_spec((384, 96), 4, min_size=1) == P("fsdp", None)
    assert fsdp_partition_spec((6, 1536), 4, min_size=1) == P(None, "fsdp")
    assert fsdp_partition_spec((7, 9), 4, min_size=1) == P()  # nothing divisible
    assert fsdp_partition_spec((96,), 4) == P()  # below the size floor
    assert fsdp_partition_spec((384, 96), 1, min_size=1) == P()  # no FSDP axis


def test_make_mesh_rejects_bad_fsdp_size():
    import jax
    import pytest

    from graspformer_jax.errors import ConfigError
    from graspformer_jax.training.sharding import make_mesh

    n = jax.device_count()
    with pytest.raises(ConfigError, match="loop.fsdp"):
        make_mesh(fsdp_size=n + 1)
    mesh = make_mesh()
    assert mesh.axis_names == ("data", "fsdp") and mesh.devices.size == n


def test_global_batch_from_process_local_keeps_rows_in_order():
    import jax

    from graspformer_jax.training.sharding import global_batch_from_process_local, make_mesh

    batch = {"x": np.arange(12, dtype=np.float32).reshape(4, 3), "n": np.arange(4)}
    out = global_batch_from_process_local(batch, make_mesh())
    assert isinstance(out["x"], jax.Array) and out["x"].shape == (4 * jax.process_count(), 3)
    np.testing.assert_array_equal(np.asarray(out["x"]), batch["x"])
    np.testing.assert_array_equal(np.asarray(out["n"]), batch["n"])


def test_split_microbatches_interleaves_rows():
    """Slice i holds rows i, i + k, ...: each device's contiguous block of the batch is cut into
    its own k slices, so no rows move between devices."""
    from graspformer_jax.errors import ConfigError
    from graspformer_jax.training.sharding import split_microbatches

    x = np.arange(16, dtype=np.float32).reshape(8, 2)
    micro = split_microbatches({"x": x}, 4)
    assert micro["x"].shape == (4, 2, 2)
    for i in range(4):
        np.testing.assert_array_equal(micro["x"][i], x[i::4])
    import pytest

    with pytest.raises(ConfigError, match="does not split into 3 micro-batches"):
        split_microbatches({"x": x}, 3)


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    if len(sys.argv) == 4 and sys.argv[1] == "worker" and sys.argv[2] in MODES:
        worker(sys.argv[2], sys.argv[3])
    else:
        raise SystemExit(f"usage: {sys.argv[0]} worker {{{','.join(MODES)}}} OUT_PREFIX")
