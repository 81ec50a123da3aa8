"""Multi-host setup and data-parallel sharding: one mesh axis `data` over every device of every process.

Each process loads its own slice of the global batch and `jax.make_array_from_process_local_data`
assembles the global array; parameters are replicated. On one host `jax.distributed` is not started.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

ENV_COORDINATOR = "TDC_COORDINATOR"
ENV_NUM_PROCESSES = "TDC_NUM_PROCESSES"
ENV_PROCESS_ID = "TDC_PROCESS_ID"


def initialize(
    coordinator_address: str | None = None, num_processes: int | None = None, process_id: int | None = None
) -> None:
    """Start `jax.distributed` when more than one process takes part; a no-op for a single process.

    Arguments default to $TDC_COORDINATOR ("host:port"), $TDC_NUM_PROCESSES, $TDC_PROCESS_ID. On CPU the
    cross-process collectives go through gloo. Must run before anything touches a JAX device.
    """
    coordinator_address = coordinator_address or os.environ.get(ENV_COORDINATOR)
    if num_processes is None:
        num_processes = _env_int(ENV_NUM_PROCESSES)
    if process_id is None:
        process_id = _env_int(ENV_PROCESS_ID)
    if num_processes is not None and num_processes < 1:
        raise ValueError(f"num_processes={num_processes}: must be >= 1")
    if num_processes is None and (coordinator_address is not None or process_id is not None):
        raise ValueError(
            "a coordinator address or process_id without num_processes: give the process count too "
            f"(or ${ENV_NUM_PROCESSES}), or none of them for one process"
        )
    if num_processes is None or num_processes == 1:
        return
    if coordinator_address is None or process_id is None:
        raise ValueError(
            f"num_processes={num_processes} also needs coordinator_address ('host:port') and process_id "
            f"(or ${ENV_COORDINATOR} and ${ENV_PROCESS_ID})"
        )
    if not 0 <= process_id < num_processes:
        raise ValueError(f"process_id={process_id}: must be in [0, {num_processes})")
    # Only read by the CPU client: without it CPU processes cannot all-reduce across each other.
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(
        coordinator_address=coordinator_address, num_processes=num_processes, process_id=process_id
    )


def _env_int(name: str) -> int | None:
    text = os.environ.get(name)
    if not text:
        return None
    try:
        return int(text)
    except ValueError:
        raise ValueError(f"${name}={text!r}: expected an integer") from None


def is_main_process() -> bool:
    """Only process 0 logs and writes files other than checkpoints."""
    return jax.process_index() == 0


def make_mesh() -> Mesh:
    """A 1-D mesh named `data` over all devices of all processes."""
    return Mesh(np.asarray(jax.devices()), ("data",))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Leading (batch) axis split over `data`, the rest whole."""
    return NamedSharding(mesh, PartitionSpec("data"))


def local_batch_size(global_batch_size: int, mesh: Mesh) -> int:
    """This process's share of the global batch; the global batch must split evenly over the devices."""
    devices = mesh.devices.size
    if global_batch_size % devices:
        raise ValueError(
            f"batch_size={global_batch_size} must be a multiple of the device count ({devices}); "
            f"set batch_size to a multiple of {devices}"
        )
    return global_batch_size // jax.process_count()


def to_global(batch: Mapping[str, np.ndarray], mesh: Mesh) -> dict[str, jax.Array]:
    """This process's numpy batch (local B) -> global arrays sharded over `data` (global B)."""
    sharding = batch_sharding(mesh)
    return {k: jax.make_array_from_process_local_data(sharding, np.asarray(v)) for k, v in batch.items()}


def local_copy(tree: Any) -> Any:
    """A replicated global pytree copied onto this process's first device (for host-local evaluation).

    A copy, not a view: the train step donates the state's buffers, which would invalidate a view.
    """
    device = jax.local_devices()[0]

    def one(x: Any) -> Any:
        if isinstance(x, jax.Array):
            shard = next((s for s in x.addressable_shards if s.device == device), x.addressable_shards[0])
            return jax.device_put(jnp.copy(shard.data), device)
        return x

    return jax.tree.map(one, tree)
