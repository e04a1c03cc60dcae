"""The mesh and the shardings of the train step: one path for one device and for many.

The mesh has two axes, ``("data", "fsdp")``, that together span every device of every process
(one CPU is a 1 x 1 mesh). The batch is split over both axes (each device holds
``global_batch / device_count`` rows); parameters and optimiser state are either replicated
(``loop.fsdp=1``: pure data parallelism) or, FSDP-style, split along one dimension over the
``"fsdp"`` axis (``loop.fsdp=N``), in which case XLA gathers them for the forward pass and
reduce-scatters the gradients. The train step is jitted once with explicit in/out shardings and
state donation (``shard_train_step``; no ``pmap``), so the same code runs on one CPU, a
multi-GPU node or a TPU pod slice. Multi-process launches call `initialize_distributed` first
(``experiments.train`` does) and feed each process's share of the batch through
`global_batch_from_process_local`.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from graspformer_jax.errors import ConfigError

DATA_AXIS = "data"
FSDP_AXIS = "fsdp"
BATCH_AXES = (DATA_AXIS, FSDP_AXIS)

#: Arrays with fewer elements than this stay replicated under FSDP (biases, norms, scalars):
#: gathering them costs more latency than their memory is worth.
FSDP_MIN_SIZE = 2**14


def initialize_distributed(
    coordinator_address: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    local_device_ids: Sequence[int] | None = None,
    cpu_collectives: str = "gloo",
    initialization_timeout: int = 300,
) -> bool:
    """Start JAX's distributed runtime when this is one of several processes.

    Arguments left ``None`` are read from ``GRASPFORMER_COORDINATOR``, ``GRASPFORMER_NUM_PROCESSES``
    and ``GRASPFORMER_PROCESS_ID``. With none of them given and ``GRASPFORMER_AUTO_DISTRIBUTED=1``,
    ``jax.distributed.initialize()`` auto-detects the cluster (TPU pod slices, SLURM, Open MPI).
    Otherwise, or with ``num_processes == 1``, nothing happens (a single-process run).
    On CPU backends the cross-process collectives use ``cpu_collectives`` (``"gloo"`` or
    ``"mpi"``); it must be set before the first computation, so call this function first.
    A process whose peers do not connect within ``initialization_timeout`` seconds fails.

    Returns True when the distributed runtime was started (or already running).
    """
    coordinator_address = coordinator_address or os.environ.get("GRASPFORMER_COORDINATOR")
    if num_processes is None and "GRASPFORMER_NUM_PROCESSES" in os.environ:
        num_processes = int(os.environ["GRASPFORMER_NUM_PROCESSES"])
    if process_id is None and "GRASPFORMER_PROCESS_ID" in os.environ:
        process_id = int(os.environ["GRASPFORMER_PROCESS_ID"])
    auto = os.environ.get("GRASPFORMER_AUTO_DISTRIBUTED", "0") == "1"
    if jax.distributed.is_initialized():
        return True
    if coordinator_address is None and num_processes is None and not auto:
        return False
    if num_processes == 1:
        return False
    if cpu_collectives:
        jax.config.update("jax_cpu_collectives_implementation", cpu_collectives)
    jax.distributed.initialize(
        coordinator_address=coordinator_address,
        num_processes=num_processes,
        process_id=process_id,
        local_device_ids=local_device_ids,
        initialization_timeout=initialization_timeout,
    )
    return True


def make_mesh(fsdp_size: int = 1, devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A ``("data", "fsdp")`` mesh over ``devices`` (default: all devices of all processes).

    ``fsdp_size`` devices share one copy of the parameters; ``1`` means plain data parallelism.
    Devices are ordered by process so that each process's devices hold consecutive batch rows.
    """
    devices = list(jax.devices() if devices is None else devices)
    count = len(devices)
    if fsdp_size < 1 or count % fsdp_size:
        raise ConfigError(f"loop.fsdp={fsdp_size} must be >= 1 and divide the {count} devices")
    devices.sort(key=lambda d: (d.process_index, d.id))
    grid = np.array(devices, dtype=object).reshape(count // fsdp_size, fsdp_size)
    return Mesh(grid, BATCH_AXES)


def params_replicated(mesh: Mesh | None) -> bool:
    """True when every device holds whole parameters (no mesh, or an ``"fsdp"`` axis of 1)."""
    return mesh is None or mesh.shape[FSDP_AXIS] == 1


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Split the leading (batch) axis over every device of ``mesh``; other axes whole."""
    return NamedSharding(mesh, PartitionSpec(BATCH_AXES))


def replicated_sharding(mesh: Mesh) -> NamedSharding:
    """A full copy on every device (scalars, metrics, rng keys, replicated parameters)."""
    return NamedSharding(mesh, PartitionSpec())


def fsdp_partition_spec(shape: Sequence[int], fsdp_size: int, min_size: int = FSDP_MIN_SIZE):
    """PartitionSpec splitting the largest ``fsdp_size``-divisible dimension over ``"fsdp"``.

    Arrays smaller than ``min_size`` elements, or with no divisible dimension, stay replicated.
    """
    if fsdp_size <= 1 or math.prod(shape) < min_size:
        return PartitionSpec()
    candidates = [(size, axis) for axis, size in enumerate(shape) if size % fsdp_size == 0]
    if not candidates:
        return PartitionSpec()
    _, axis = max(candidates)
    spec = [None] * len(shape)
    spec[axis] = FSDP_AXIS
    return PartitionSpec(*spec)


def state_shardings(state: Any, mesh: Mesh) -> Any:
    """A pytree of `NamedSharding` matching ``state`` (arrays or `jax.ShapeDtypeStruct`s):
    FSDP-split leaves when the mesh's ``"fsdp"`` axis is longer than 1, else replicated.
    Works for any pytree: a train state, parameters alone, an optax state."""
    fsdp_size = mesh.shape[FSDP_AXIS]
    return jax.tree.map(
        lambda leaf: NamedSharding(mesh, fsdp_partition_spec(getattr(leaf, "shape", ()),
                                                             fsdp_size)), state)


def on_mesh(abstract: Any, shardings: Any) -> Any:
    """``jax.ShapeDtypeStruct``s of ``abstract`` carrying ``shardings`` (an orbax restore
    target that restores straight into the mesh layout)."""
    return jax.tree.map(lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s),
                        abstract, shardings)


def global_batch_from_process_local(local_batch: Any, mesh: Mesh) -> Any:
    """Assemble the global batch from each process's rows (a dict or pytree of NumPy arrays).

    Every process passes its own ``B / process_count`` rows (the iterator's process share);
    the result is a pytree of global `jax.Array`s of batch ``B`` split over all devices.
    In a single process this is a plain sharded `device_put`.
    """
    sharding = batch_sharding(mesh)
    local_devices = len(mesh.local_devices)

    def to_global(array):
        array = np.asarray(array)
        if array.ndim == 0 or array.shape[0] % local_devices:
            raise ValueError(
                f"process-local batch axis {array.shape[:1]} must be divisible by this "
                f"process's {local_devices} devices"
            )
        return jax.make_array_from_process_local_data(sharding, array)

    return jax.tree.map(to_global, local_batch)


def shard_train_step(
    train_step: Callable,
    mesh: Mesh,
    state_sharding: Any,
    donate_state: bool = True,
) -> Callable:
    """Jit ``train_step(state, batch, rng, lr) -> (state, metrics)`` with explicit shardings.

    ``state_sharding`` is `state_shardings(...)` of the state; the batch (any pytree of arrays
    with a leading batch axis) is split over all devices; the rng key, the learning rate and
    the metrics are replicated. With ``donate_state`` the input state's buffers are reused for
    the output, so do not touch the old state after the call.
    """
    batch = batch_sharding(mesh)
    replicated = replicated_sharding(mesh)
    return jax.jit(
        train_step,
        in_shardings=(state_sharding, batch, replicated, replicated),
        out_shardings=(state_sharding, replicated),
        donate_argnums=(0,) if donate_state else (),
    )


def split_microbatches(batch: Any, num_microbatches: int, mesh: Mesh | None = None) -> Any:
    """(B, ...) leaves -> (k, B / k, ...), micro-batch ``i`` = rows ``i, i + k, i + 2k, ...``.

    Interleaving keeps every micro-batch spread over all devices when the batch axis is split
    in contiguous blocks (each device's block is cut into its own k slices), so no data moves.
    """
    k = num_microbatches

    def split(x):
        if x.shape[0] % k:
            raise ConfigError(f"a batch of {x.shape[0]} rows does not split into {k} "
                              "micro-batches (loop.microbatches)")
        x = x.reshape(x.shape[0] // k, k, *x.shape[1:]).swapaxes(0, 1)
        if mesh is not None:
            spec = PartitionSpec(None, BATCH_AXES)
            x = jax.lax.with_sharding_constraint(x, NamedSharding(mesh, spec))
        return x

    return jax.tree.map(split, batch)


def check_batch_layout(batch: int, microbatches: int, mesh) -> None:
    """The global batch must split evenly over the devices, and so must each micro-batch."""
    devices, k = mesh.devices.size, microbatches
    if batch % (devices * k):
        raise ConfigError(
            f"data.batch_size={batch} must be divisible by the {devices} device(s) times "
            f"loop.microbatches={k} (data parallel over {jax.process_count()} process(es)); "
            f"set data.batch_size to a multiple of {devices * k}")
