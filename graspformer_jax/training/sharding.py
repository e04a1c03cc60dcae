"""Data-parallel and FSDP-style sharding of the train step over a `jax.sharding.Mesh`.

The mesh has two axes, ``("data", "fsdp")``, that together span every device of every process.
The batch is split over both axes (each device holds ``global_batch / device_count`` rows);
parameters and optimiser state are either replicated (pure data parallelism, ``fsdp_size=1``)
or, FSDP-style, split along one dimension over the ``"fsdp"`` axis, in which case XLA gathers
them for the forward pass and reduce-scatters the gradients. The train step is one
``jax.jit`` with explicit in/out shardings (no ``pmap``), so the same code runs on one CPU,
a multi-GPU node or a TPU pod slice; multi-process launches call `initialize_distributed`
first and feed each process's share of the batch through `global_batch_from_process_local`.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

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
        raise ValueError(f"fsdp_size={fsdp_size} must be >= 1 and divide the {count} devices")
    devices.sort(key=lambda d: (d.process_index, d.id))
    grid = np.array(devices, dtype=object).reshape(count // fsdp_size, fsdp_size)
    return Mesh(grid, BATCH_AXES)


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


def state_shardings(state: Any, mesh: Mesh, fsdp: bool | None = None) -> Any:
    """A pytree of `NamedSharding` matching ``state`` (arrays or `jax.ShapeDtypeStruct`s).

    ``fsdp`` defaults to ``mesh.shape["fsdp"] > 1``; when False everything is replicated.
    Works for any pytree: a train state, parameters alone, an optax state.
    """
    fsdp_size = mesh.shape[FSDP_AXIS]
    fsdp = fsdp_size > 1 if fsdp is None else fsdp

    def leaf_sharding(leaf):
        shape = getattr(leaf, "shape", ())
        spec = fsdp_partition_spec(shape, fsdp_size) if fsdp else PartitionSpec()
        return NamedSharding(mesh, spec)

    return jax.tree.map(leaf_sharding, state)


def shard_state(state: Any, shardings: Any) -> Any:
    """Place ``state`` (host or device arrays, identical on every process) on the mesh."""
    return jax.device_put(state, shardings)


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
    """Jit ``train_step(state, batch, rng) -> (state, metrics)`` with explicit shardings.

    ``state_sharding`` is `state_shardings(...)` of the state; the batch (any pytree of arrays
    with a leading batch axis) is split over all devices; the rng key and the metrics are
    replicated. With ``donate_state`` the input state's buffers are reused for the output,
    so do not touch the old state after the call.
    """
    batch = batch_sharding(mesh)
    replicated = replicated_sharding(mesh)
    return jax.jit(
        train_step,
        in_shardings=(state_sharding, batch, replicated),
        out_shardings=(state_sharding, replicated),
        donate_argnums=(0,) if donate_state else (),
    )


def shard_eval_step(eval_step: Callable, mesh: Mesh, state_sharding: Any) -> Callable:
    """Jit ``eval_step(state, batch) -> outputs`` with the batch split and outputs batch-split."""
    return jax.jit(
        eval_step,
        in_shardings=(state_sharding, batch_sharding(mesh)),
        out_shardings=batch_sharding(mesh),
    )


def accumulating_optimizer(tx, num_microbatches: int):
    """``tx`` applied once every ``num_microbatches`` calls to the mean of their gradients.

    Pair it with `microbatched_step`; ``num_microbatches == 1`` returns ``tx`` unchanged. The
    learning-rate schedule inside ``tx`` counts real updates, not micro-steps.
    """
    import optax

    if num_microbatches < 1:
        raise ValueError(f"num_microbatches={num_microbatches} must be >= 1")
    if num_microbatches == 1:
        return tx
    return optax.MultiSteps(tx, every_k_schedule=num_microbatches).gradient_transformation()


def split_microbatches(batch: Any, num_microbatches: int, mesh: Mesh | None = None) -> Any:
    """(B, ...) leaves -> (k, B / k, ...), micro-batch ``i`` = rows ``i, i + k, i + 2k, ...``.

    Interleaving keeps every micro-batch spread over all devices when the batch axis is split
    in contiguous blocks (each device's block is cut into its own k slices), so no data moves.
    """
    k = num_microbatches

    def split(x):
        if x.shape[0] % k:
            raise ValueError(f"batch of {x.shape[0]} rows does not split into {k} micro-batches")
        x = x.reshape(x.shape[0] // k, k, *x.shape[1:]).swapaxes(0, 1)
        if mesh is not None:
            spec = PartitionSpec(None, BATCH_AXES)
            x = jax.lax.with_sharding_constraint(x, NamedSharding(mesh, spec))
        return x

    return jax.tree.map(split, batch)


def microbatched_step(train_step: Callable, num_microbatches: int, mesh: Mesh | None = None):
    """``train_step`` run over ``num_microbatches`` slices of the batch in one ``lax.scan``.

    The optimiser of the state must come from `accumulating_optimizer` with the same count, so
    that the parameters move once per call, by the mean gradient; peak activation memory is
    that of one micro-batch. Metrics are averaged over the micro-batches. The state's step
    counter advances by ``num_microbatches`` per call.
    """
    k = num_microbatches
    if k == 1:
        return train_step

    def step(state, batch, rng):
        micro = split_microbatches(batch, k, mesh)
        rngs = jax.random.split(rng, k)

        def body(carry, inputs):
            micro_batch, micro_rng = inputs
            return train_step(carry, micro_batch, micro_rng)

        state, metrics = jax.lax.scan(body, state, (micro, rngs))
        return state, jax.tree.map(lambda m: m.mean(axis=0), metrics)

    return step



class DataParallel:
    """The pieces a training loop needs, in one object (one mesh, one state layout).

    Usage::

        initialize_distributed()                       # no-op in a single process
        dp = DataParallel(fsdp_size=1)
        it = ShardIterator(path, global_batch // jax.process_count(),
                           process_index=jax.process_index(), process_count=jax.process_count())
        state = dp.place_state(state)                  # replicated or FSDP-sharded
        step = dp.wrap_step(make_train_step(model, tx, objective))
        state, metrics = step(state, dp.global_batch(next(it)), rng)
    """

    def __init__(self, fsdp_size: int = 1, devices: Sequence[jax.Device] | None = None):
        self.mesh = make_mesh(fsdp_size, devices)
        self.fsdp = fsdp_size > 1
        self.state_sharding = None

    @property
    def device_count(self) -> int:
        return self.mesh.devices.size

    def place_state(self, state: Any) -> Any:
        """Put ``state`` on the mesh and remember its layout for `wrap_step`."""
        self.state_sharding = state_shardings(state, self.mesh, fsdp=self.fsdp)
        return shard_state(state, self.state_sharding)

    def abstract_state(self, abstract: Any) -> Any:
        """``jax.ShapeDtypeStruct``s with this layout (an orbax restore target)."""
        self.state_sharding = state_shardings(abstract, self.mesh, fsdp=self.fsdp)
        return jax.tree.map(lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s),
                            abstract, self.state_sharding)

    def wrap_step(self, train_step: Callable, donate_state: bool = True) -> Callable:
        """`shard_train_step` with the layout of the last `place_state` / `abstract_state`."""
        if self.state_sharding is None:
            raise RuntimeError("DataParallel.wrap_step: call place_state(state) first")
        return shard_train_step(train_step, self.mesh, self.state_sharding, donate_state)

    def global_batch(self, local_batch: Any) -> Any:
        """This process's rows of the batch -> the global batch split over all devices."""
        return global_batch_from_process_local(local_batch, self.mesh)
