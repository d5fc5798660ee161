"""The chunked closed-loop simulation sharded over the visible devices, and the CPU
thread-pool guard that keeps jaxlib's batched LU from deadlocking.

One jitted call simulates ``n_devices`` chunks, its inputs sharded over the lam axis so that
each device holds exactly one chunk: the program each device runs has the same shapes
whatever the device count, which is what makes the stored bytes identical on one device and
on many.
"""

from __future__ import annotations

import functools
import os
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from rdjax.errors import UserError
from rdjax.numerics.simulate import BACKSTEPPING, SimConfig, simulate_batch


def _simulate_chunks(lams, u0s, *, cfg: SimConfig):
    traj, k1, g1 = simulate_batch(lams, u0s, cfg=cfg, controller=BACKSTEPPING)
    return dict(
        U=traj.U,
        p=traj.p,
        l2T=traj.l2[..., -1],
        maxU=jnp.max(jnp.abs(traj.U), axis=-1),
        k1=k1,
        g1=g1,
    )


@functools.lru_cache(maxsize=8)
def sharded_runner(cfg: SimConfig, devices: tuple):
    """Jitted chunk simulator with inputs and outputs sharded over the lam axis of ``devices``
    (cached so that repeated data sets in one process compile once)."""
    from jax.sharding import AxisType, NamedSharding, PartitionSpec

    mesh = jax.make_mesh((len(devices),), ("lam",), axis_types=(AxisType.Auto,),
                         devices=devices)
    sharding = NamedSharding(mesh, PartitionSpec("lam"))
    fn = jax.jit(
        functools.partial(_simulate_chunks, cfg=cfg),
        in_shardings=(sharding, sharding),
        out_shardings=sharding,
    )
    return fn, sharding


def put_global(host: np.ndarray, sharding) -> jax.Array:
    """A global array from a host array every process holds in full (multi-host safe)."""
    return jax.make_array_from_callback(host.shape, sharding, lambda idx: host[idx])


def _cpu_pool_size() -> int:
    for var in ("PJRT_NPROC", "NPROC"):  # what XLA's CPU client sizes its thread pool from
        v = os.environ.get(var)
        if v is not None and v.strip().isdigit():
            return int(v)
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def cpu_pool_env(n_devices: int) -> dict[str, str]:
    """Environment to set (before jax starts its CPU backend) so that ``n_devices`` CPU devices
    can run LAPACK calls concurrently: jaxlib 0.10's batched LU waits inside a thread-pool task
    for tasks queued on the same pool, which deadlocks once every pool thread holds a device's
    computation (seen here: 2 forced devices on 2 cores hang about half the time)."""
    if n_devices <= 1 or _cpu_pool_size() > n_devices:
        return {}
    return {"PJRT_NPROC": str((os.cpu_count() or 1) + n_devices)}


def usable_devices(devices) -> tuple:
    devices = tuple(jax.devices() if devices is None else devices)
    if not devices:
        raise UserError("no JAX devices to run on")
    local = [d for d in devices if d.process_index == jax.process_index()]
    if local and local[0].platform == "cpu" and len(local) > 1 and _cpu_pool_size() <= len(local):
        warnings.warn(
            f"{len(local)} CPU devices but a {_cpu_pool_size()}-thread XLA pool: concurrent "
            f"LAPACK calls can deadlock, so the data are generated on one device (same bytes). "
            f"Set PJRT_NPROC={(os.cpu_count() or 1) + len(local)} before starting Python to use "
            f"all of them (`rdjax data` does this itself).",
            RuntimeWarning,
            stacklevel=3,
        )
        return (local[0],)
    return devices
