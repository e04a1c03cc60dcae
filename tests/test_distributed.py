"""Two processes on 127.0.0.1, two CPU devices each, train one model through jax.distributed.

Each process reads only its share of a synthetic shard set (the iterator's process sharding),
feeds it with `global_batch_from_process_local`, runs the sharded train step over the 4-device
mesh (CPU collectives: gloo), then both save one orbax checkpoint together and restore it.
The test checks: the processes saw disjoint samples, their losses and final parameters are
identical (bit for bit: the all-reduced update is computed the same way on every device),
the parameters did move, and the restored checkpoint equals the trained state on both.
The workers are this file run as a script; both are killed at the end whatever happens.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
S = 64
SAMPLES = 24  # one epoch = STEPS batches of PER_PROCESS_BATCH on each process
PER_PROCESS_BATCH = 4
STEPS = 3
TIMEOUT_S = 400


def write_synthetic_shards(directory: Path, n: int = SAMPLES) -> Path:
    """A train shard set of ``n`` random S x S images with 1-4 random grasps each."""
    from graspformer_jax.data import shards, transforms
    from graspformer_jax.data.readers.sample import Sample

    rng = np.random.default_rng(0)
    ids = [f"synthetic/{i}" for i in range(n)]
    writer = shards.ShardWriter(directory, config={"size": S, "test": "distributed"},
                                source_ids=ids, split="train", shard_size=8)
    for i, source_id in enumerate(ids):
        g = int(rng.integers(1, 5))
        grasps = np.concatenate([rng.uniform(12, S - 12, (g, 2)), rng.uniform(10, 30, (g, 2)),
                                 rng.uniform(-1.5, 1.5, (g, 1))], axis=1)
        sample = Sample(image=rng.integers(0, 256, (S, S, 3), dtype=np.uint8), grasps=grasps,
                        classes=np.zeros(g, np.int32), instances=np.zeros(g, np.int32),
                        source_id=source_id)
        writer.add(transforms.transform_sample(sample, (0, 0, S), S, 0.0), i, 0)
    writer.finish()
    return directory


def worker(process_id: int, port: int, shard_dir: str, out_dir: str) -> None:
    """One of the two processes: train STEPS steps, checkpoint, restore, write a report."""
    from graspformer_jax.training import sharding

    sharding.initialize_distributed(f"127.0.0.1:{port}", num_processes=2, process_id=process_id,
                                    initialization_timeout=120)
    import jax

    from graspformer_jax.configs import (
        ObjectiveConfig,
        OptimConfig,
        detector_config,
        swin_config,
    )
    from graspformer_jax.data.iterator import ShardIterator
    from graspformer_jax.models.detector import GraspDetector
    from graspformer_jax.training.checkpoints import Checkpointer
    from graspformer_jax.training.optim import optimizer_at
    from graspformer_jax.training.state import create_train_state
    from graspformer_jax.training.step import make_train_step, step_inputs

    assert jax.process_count() == 2 and jax.device_count() == 4 and jax.local_device_count() == 2
    # swin_test with one block a stage: what is tested is the processes' agreement, and each
    # compiles this program of its own (SGD on a 4-device mesh; one block a stage compiles
    # the test model's train step in ~14 % less CPU time at O0).
    model = GraspDetector(detector_config("swin_test", encoder=swin_config(
        "swin_test", depths=(1, 1, 1, 1))))
    optim = OptimConfig(name="sgd", lr=0.05, momentum=0.9, schedule="constant")
    tx = optimizer_at(optim)(optim.lr)
    step = make_train_step(model, optimizer_at(optim), ObjectiveConfig(level_assignment="all"))
    mesh = sharding.make_mesh()
    assert mesh.devices.size == 4
    state = jax.jit(lambda: create_train_state(model, tx, jax.random.PRNGKey(0), S))()
    initial = jax.tree.map(np.asarray, state.params)
    shardings = sharding.state_shardings(state, mesh)
    state = jax.device_put(state, shardings)
    sharded_step = sharding.shard_train_step(step, mesh, shardings)
    it = ShardIterator(shard_dir, PER_PROCESS_BATCH, shuffle=True, seed=0, prefetch=0,
                       process_index=jax.process_index(), process_count=jax.process_count())
    losses, seen = [], []
    for i in range(STEPS):
        local = next(it)
        seen += [int(x) for x in local["index"]]
        batch = sharding.global_batch_from_process_local(step_inputs(local), mesh)
        state, metrics = sharded_step(state, batch, jax.random.PRNGKey(100 + i),
                                      np.float32(optim.lr))
        losses.append(float(metrics["loss"]))
    params = jax.tree.map(np.asarray, state.params)

    with Checkpointer(Path(out_dir) / "checkpoints", async_save=False) as ckpt:
        ckpt.save(STEPS, state, iterator_state=it.get_state(), meta={"test": "distributed"})
        ckpt.wait()
        restored, _, _ = ckpt.restore(STEPS, state)
    restored_equal = all(jax.tree.leaves(jax.tree.map(
        lambda a, b: bool(np.array_equal(np.asarray(a), b)), restored.params, params)))
    restored_sharded = all(r.sharding == s.sharding for r, s in
                           zip(jax.tree.leaves(restored.params), jax.tree.leaves(state.params),
                               strict=True))
    moved = max(float(np.max(np.abs(a - b)))
                for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(initial), strict=True))
    flat = {jax.tree_util.keystr(p): v for p, v in jax.tree_util.tree_flatten_with_path(params)[0]}
    np.savez(Path(out_dir) / f"params_{process_id}.npz", **flat)
    (Path(out_dir) / f"report_{process_id}.json").write_text(json.dumps({
        "losses": losses, "seen": seen, "moved": moved, "restored_equal": restored_equal,
        "restored_sharded": restored_sharded, "step": int(restored.step)}))
    it.close()
    jax.distributed.shutdown()


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def test_two_processes_train_to_identical_parameters(tmp_path):
    shard_dir = write_synthetic_shards(tmp_path / "shards")
    port = free_port()
    env = {**os.environ, "JAX_PLATFORMS": "cpu",
           "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} "
                        "--xla_force_host_platform_device_count=2",
           "PYTHONPATH": f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    logs = [open(tmp_path / f"worker_{i}.log", "w") for i in range(2)]  # noqa: SIM115
    procs = [subprocess.Popen([sys.executable, __file__, "worker", str(i), str(port),
                               str(shard_dir), str(tmp_path)],
                              env=env, cwd=ROOT, stdout=logs[i], stderr=subprocess.STDOUT)
             for i in range(2)]
    deadline = time.monotonic() + TIMEOUT_S
    try:
        for proc in procs:
            proc.wait(timeout=max(1.0, deadline - time.monotonic()))
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        for log in logs:
            log.close()
    tails = [(tmp_path / f"worker_{i}.log").read_text()[-3000:] for i in range(2)]
    assert [p.returncode for p in procs] == [0, 0], tails

    reports = [json.loads((tmp_path / f"report_{i}.json").read_text()) for i in range(2)]
    params = [dict(np.load(tmp_path / f"params_{i}.npz")) for i in range(2)]
    # Each process read its own share: disjoint samples, together PER_PROCESS_BATCH*2 per step.
    seen = [set(r["seen"]) for r in reports]
    assert not seen[0] & seen[1]
    assert len(seen[0]) == len(seen[1]) == PER_PROCESS_BATCH * STEPS
    # One model: identical losses and parameters on both processes, and it trained.
    assert reports[0]["losses"] == reports[1]["losses"]
    assert np.all(np.isfinite(reports[0]["losses"]))
    assert reports[0]["moved"] > 1e-3
    assert params[0].keys() == params[1].keys()
    for name in params[0]:
        np.testing.assert_array_equal(params[0][name], params[1][name], err_msg=name)
    # The orbax checkpoint written by both processes restores the same sharded state.
    for r in reports:
        assert r["restored_equal"] and r["restored_sharded"] and r["step"] == STEPS


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    if len(sys.argv) == 6 and sys.argv[1] == "worker":
        worker(int(sys.argv[2]), int(sys.argv[3]), sys.argv[4], sys.argv[5])
    else:
        raise SystemExit(f"usage: {sys.argv[0]} worker PROCESS_ID PORT SHARD_DIR OUT_DIR")
