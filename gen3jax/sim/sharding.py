"""The scenario batch sharded across every visible device: one 1-D mesh, axis ``"batch"``.

Scenarios (and anything else with a leading batch axis) are placed with
``NamedSharding(mesh, P("batch"))``, gains and the plant replicated with ``NamedSharding(mesh,
P())``. The rollout and the loss are the same jitted functions as on one device: XLA's SPMD
partitioner runs each device's slice of the ``vmap`` and inserts the all-reduce that the batch
mean of the loss (and so its gradient w.r.t. the replicated gains) needs. Nothing changes between
1 and N devices, or N hosts after ``jax.distributed.initialize()`` (``results/tuning/README.md``).

The batch size must be a multiple of the device count: :func:`pad` repeats the last scenario to
get there (drop the padded results with ``[:n]``).

Example::

    mesh = batch_mesh()
    scn = shard(pad(scn, mesh.size)[0], mesh)
    gains = replicate(gains, mesh)
    carry, rec = simulate(plant, cfg, gains, scn)      # rec sharded along the batch
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

AXIS = "batch"


def batch_mesh(devices=None) -> Mesh:
    """A 1-D mesh named ``"batch"`` over ``devices`` (default: every device JAX sees, all hosts)."""
    devices = jax.devices() if devices is None else list(devices)
    if not devices:
        raise ValueError("batch_mesh: no devices")
    return Mesh(np.asarray(devices), (AXIS,))


def batch_sharding(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P(AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def shard(tree, mesh: Mesh):
    """Every leaf split along its leading (batch) axis over the mesh.

    Raises:
      ValueError: a leaf whose leading axis is not a multiple of the device count (use :func:`pad`).
    """
    n_dev = mesh.size
    if n_dev == 1:  # left as they are: the same compiled code (and jit cache entry) as without a mesh
        return tree
    for leaf in jax.tree.leaves(tree):
        if np.ndim(leaf) == 0 or np.shape(leaf)[0] % n_dev:
            raise ValueError(f"shard: batch axis of length {np.shape(leaf)[:1]} is not a multiple of the "
                             f"{n_dev} devices; pad the batch first (sharding.pad)")
    return _put(tree, batch_sharding(mesh))


def _put(tree, sharding):
    """device_put, or, across several processes (hosts), a global array assembled from each process's
    copy of the same full batch (every process samples the same scenarios from the same seed)."""
    if jax.process_count() == 1:
        return jax.device_put(tree, sharding)

    def one(x):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])

    return jax.tree.map(one, tree)


def replicate(tree, mesh: Mesh):
    """Every leaf copied to every device of the mesh."""
    if mesh.size == 1:
        return tree
    return _put(tree, replicated(mesh))


def pad(tree, multiple: int):
    """``(padded, n)``: the batch grown to a multiple of ``multiple`` by repeating its last entry; n the
    original batch size."""
    n = int(np.shape(jax.tree.leaves(tree)[0])[0])
    if n == 0:
        raise ValueError("pad: empty batch")
    extra = (-n) % int(multiple)
    if not extra:
        return tree, n
    return jax.tree.map(lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], extra, axis=0)], axis=0), tree), n
