"""Data parallelism over all visible JAX devices with ``jax.sharding``.

The batch axis (leading axis of every array of a batch pytree) is split over a 1-D device mesh named ``data``;
parameters and optimiser state are replicated. XLA's SPMD partitioner then inserts the gradient all-reduce, so the
jitted training step is the same function as on one device and agrees with it up to float reduction order.
On one device every helper is a no-op placement.
"""

from __future__ import annotations

import equinox as eqx
import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

DATA_AXIS = "data"


def data_mesh(devices: list | None = None) -> Mesh:
    """A 1-D mesh over ``devices`` (default: all visible devices)."""
    devices = jax.devices() if devices is None else devices
    return Mesh(np.asarray(devices), (DATA_AXIS,))


def replicate(tree, mesh: Mesh):
    """Place every array leaf of ``tree`` on all devices of ``mesh`` (non-array leaves untouched)."""
    sharding = NamedSharding(mesh, PartitionSpec())
    return eqx.filter_shard(tree, sharding)


def shard_batch(batch, mesh: Mesh):
    """Split every array leaf of ``batch`` along its leading axis over ``mesh``.

    Raises ``ValueError`` when the batch size is not a multiple of the device count (drop or pad the last batch).
    """
    n_devices = mesh.devices.size
    sizes = {leaf.shape[0] for leaf in jax.tree_util.tree_leaves(batch) if hasattr(leaf, "shape") and leaf.ndim}
    for size in sizes:
        if size % n_devices:
            raise ValueError(f"batch of {size} scenes does not split over {n_devices} devices")
    sharding = NamedSharding(mesh, PartitionSpec(DATA_AXIS))
    return jax.tree_util.tree_map(lambda x: jax.device_put(x, sharding), batch)
