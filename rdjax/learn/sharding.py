"""Data-parallel training over the visible devices: parameters replicated, batches sharded on
the 'data' axis of a one-dimensional mesh.

Over several processes (``rdjax train --distributed``) the mesh holds every process's devices;
each process holds the whole host batch (the same shuffling everywhere) and gives its devices
their rows of it (``jax.make_array_from_callback``); the parameters are replicated the same
way.  On one process these are plain ``jax.device_put``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from rdjax.errors import UserError


def data_mesh(devices=None) -> jax.sharding.Mesh:
    devs = list(devices) if devices is not None else jax.devices()
    return jax.make_mesh(
        (len(devs),), ("data",), axis_types=(jax.sharding.AxisType.Auto,), devices=devs
    )


def effective_batch(batch_size: int, n_train: int, n_dev: int) -> int:
    b = min(batch_size, n_train)
    b = (b // n_dev) * n_dev
    if b < 1:
        raise UserError(
            f"{n_train} training sequences cannot fill a batch across {n_dev} devices"
        )
    return b


def _global(a, sharding) -> jax.Array:
    """A global array from a host array every process holds in full."""
    a = np.asarray(a)
    return jax.make_array_from_callback(a.shape, sharding, lambda idx: a[idx])


def put_sharded(mesh, *arrays):
    sh = NamedSharding(mesh, P("data"))
    if jax.process_count() > 1:
        return tuple(_global(a, sh) for a in arrays)
    return tuple(jax.device_put(jnp.asarray(a), sh) for a in arrays)


def put_replicated(mesh, tree, *, commit: bool = True):
    """Every leaf of ``tree`` replicated on the mesh (the same values on every process).
    ``commit=False``: on one process, plain ``jnp.asarray`` (jit places it)."""
    repl = NamedSharding(mesh, P())
    if jax.process_count() > 1:
        return jax.tree.map(lambda a: _global(a, repl), tree)
    if not commit:
        return jax.tree.map(jnp.asarray, tree)
    return jax.device_put(tree, repl)
