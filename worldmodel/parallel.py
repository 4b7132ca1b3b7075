"""Data parallelism through ``jax.sharding``: one mesh axis ``data`` over all visible devices.

Parameters and optimiser state are replicated; each batch is split along its first axis; XLA inserts the
gradient all-reduce. Multi-host: call :func:`init_distributed` (``worldmodel train --coordinator HOST:PORT
--num-processes N --process-id I``) before anything touches a device; every process then sees the global mesh,
holds the full dataset and runs the same program.
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P


def init_distributed(coordinator: str | None, num_processes: int | None, process_id: int | None) -> None:
    if coordinator is None:
        return
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes,
                               process_id=process_id)


def make_mesh(devices=None) -> Mesh:
    devices = jax.devices() if devices is None else devices
    return Mesh(np.asarray(devices), ("data",))


def batch_sharding(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P("data"))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def replicate(tree, mesh: Mesh):
    """Place a pytree of (device or host) arrays fully replicated on the mesh."""
    return jax.device_put(tree, replicated(mesh))


def _global(x, sharding):
    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])


def replicate_host(tree, mesh: Mesh):
    """Host arrays -> replicated global arrays (works with several processes too)."""
    s = replicated(mesh)
    return jax.tree.map(lambda x: _global(x, s), tree)


def shard_batch(tree, mesh: Mesh):
    """Host batch arrays (global batch on every process) -> arrays split along axis 0 over the mesh."""
    s = batch_sharding(mesh)
    return jax.tree.map(lambda x: _global(x, s), tree)
