"""Data-parallel and FSDP sharding helpers (graspformer_jax/training/sharding.py), on this
process's CPU device. Training on a 4-device 2 x 2 (data x FSDP) mesh against one device, losses,
gradient norms, parameters and resume, is tests/test_loop_sharded.py; the replicated
data-parallel layout over two processes is tests/test_distributed.py.
"""

from __future__ import annotations

import numpy as np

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
