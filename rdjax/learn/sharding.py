"""Data-parallel training over the visible devices: parameters replicated, batches sharded on
the 'data' axis of a one-dimensional mesh.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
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


def put_sharded(mesh, *arrays):
    sh = NamedSharding(mesh, P("data"))
    return tuple(jax.device_put(jnp.asarray(a), sh) for a in arrays)
