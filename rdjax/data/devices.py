"""The chunked closed-loop simulation sharded over the visible devices, the CPU thread-pool
guard that keeps jaxlib's batched LU from deadlocking, and the few helpers of a run over
several processes (``join_cluster``, ``agree``, ``barrier``, ``primary_lock``).

One jitted call simulates ``n_devices`` chunks, its inputs sharded over the lam axis so that
each device holds exactly one chunk: the program each device runs has the same shapes
whatever the device count, which is what makes the stored bytes identical on one device and
on many.
"""

from __future__ import annotations

import contextlib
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
        first = {}  # one device per process (the first), so that every process takes part
        for d in devices:
            first.setdefault(d.process_index, d)
        return tuple(first.values())
    return devices


# --- several processes (jax.distributed) --------------------------------------------------

def join_cluster(*, coordinator: str | None = None, num_processes: int | None = None,
                 process_id: int | None = None, timeout: float = 300.0) -> None:
    """Join a multi-process JAX run (``jax.distributed.initialize``) before any computation.

    With ``num_processes`` and ``process_id`` (and ``coordinator`` or
    ``$JAX_COORDINATOR_ADDRESS``) the processes first meet on the coordinator's port in plain
    Python (``_rendezvous``): a coordinator that never comes, a peer that never comes, or two
    processes that disagree is a one-line ``UserError`` after at most ``timeout`` seconds
    (jax's own client aborts the process with a C++ trace instead).  Without them, jax
    detects the cluster (SLURM, Open MPI, ...) itself."""
    import jax

    coordinator = coordinator or os.environ.get("JAX_COORDINATOR_ADDRESS") or None
    explicit = num_processes is not None or process_id is not None
    if explicit:
        if num_processes is None or process_id is None or coordinator is None:
            raise UserError("a process of a cluster given by hand needs --coordinator HOST:PORT "
                            "(or JAX_COORDINATOR_ADDRESS), --num-processes N and --process-id I")
        if num_processes < 1 or not 0 <= process_id < num_processes:
            raise UserError(f"--process-id must be in 0..{num_processes - 1} and --num-processes "
                            f">= 1, got {process_id} of {num_processes}")
        host, port = _host_port(coordinator)
        _rendezvous(host, port, num_processes, process_id, timeout)
    try:
        # a short shutdown barrier: after a failure the others are stopped within a minute
        jax.distributed.initialize(coordinator, num_processes, process_id,
                                   initialization_timeout=max(1, int(timeout)),
                                   shutdown_timeout_seconds=60)
        _first_barrier()
    except Exception as e:  # one line, whatever jax raises
        hint = "" if explicit or coordinator else (
            " (no cluster detected: give --coordinator, --num-processes and --process-id)")
        raise UserError(f"cannot join the cluster: {type(e).__name__}: "
                        f"{str(e).splitlines()[0] if str(e) else ''}{hint}") from None


def _first_barrier() -> None:
    """All processes meet once: the CPU collectives connect here, and gloo says so on stdout
    (from C++), which is the command's output: that line goes to stderr instead."""
    import sys

    sys.stdout.flush()
    saved = os.dup(1)
    try:
        os.dup2(2, 1)
        barrier("joined")
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def _host_port(address: str) -> tuple[str, int]:
    host, _, port = address.rpartition(":")
    host = host.strip("[]")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise UserError(f"coordinator address must be HOST:PORT, got {address!r}")
    return host, int(port)


def _rendezvous(host: str, port: int, n: int, pid: int, timeout: float) -> None:
    """Every process of an n-process run says hello to process 0 on host:port, and goes on
    only once all n are there (then jax's coordination service takes the port over)."""
    import socket
    import time

    deadline = time.monotonic() + timeout
    hello = f"rdjax-cluster {n} {pid}\n".encode()
    if pid != 0:
        while True:
            try:
                s = socket.create_connection((host, port), timeout=1.0)
                break
            except OSError as e:
                if time.monotonic() > deadline:
                    raise UserError(f"process {pid}: no coordinator (process 0) at {host}:{port} "
                                    f"after {timeout:g} s ({e.strerror or e}); start process 0 "
                                    f"there, or check --coordinator") from None
                time.sleep(0.2)
        with s:
            s.sendall(hello)
            s.settimeout(max(1.0, deadline - time.monotonic()) + 5.0)
            try:
                reply = s.makefile("rb").readline().decode(errors="replace").strip()
            except OSError:
                reply = ""
        if reply != "go":
            why = reply[4:] if reply.startswith("bad ") else "the coordinator went away"
            raise UserError(f"process {pid}: the cluster at {host}:{port} did not form: {why}")
        return
    if n == 1:
        return
    peers: dict[int, socket.socket] = {}
    try:
        dual = socket.has_dualstack_ipv6()  # every address of this host, as jax's service
        try:
            srv = socket.create_server(("", port), family=socket.AF_INET6 if dual else
                                       socket.AF_INET, backlog=n, dualstack_ipv6=dual)
        except OSError as e:
            raise UserError(f"process 0 cannot listen on port {port}: {e.strerror or e} "
                            f"(choose another --coordinator port)") from None
        with srv:
            while len(peers) < n - 1:
                left = deadline - time.monotonic()
                if left <= 0:
                    missing = sorted(set(range(1, n)) - set(peers))
                    raise UserError(f"process 0: processes {missing} of {n} did not come to "
                                    f"{host}:{port} within {timeout:g} s")
                srv.settimeout(min(left, 1.0))
                try:
                    conn, _ = srv.accept()
                except TimeoutError:
                    continue
                conn.settimeout(max(1.0, deadline - time.monotonic()))
                try:
                    words = conn.makefile("rb").readline().decode(errors="replace").split()
                except OSError:
                    words = []
                bad = _bad_hello(words, n, peers)
                if bad:
                    with contextlib.suppress(OSError):
                        conn.sendall(f"bad {bad}\n".encode())
                    conn.close()
                    raise UserError(f"process 0: {bad}")
                peers[int(words[2])] = conn
        for conn in peers.values():  # the peers close first: the port is free for jax at once
            conn.sendall(b"go\n")
        for conn in peers.values():
            with contextlib.suppress(OSError):
                conn.settimeout(10.0)
                conn.recv(1)
            conn.close()
        peers.clear()
    finally:  # on failure: tell the peers already there
        for conn in peers.values():
            with contextlib.suppress(OSError):
                conn.sendall(b"bad process 0 gave up (see its error)\n")
            conn.close()


def _bad_hello(words: list[str], n: int, peers: dict) -> str | None:
    if len(words) != 3 or words[0] != "rdjax-cluster" or not all(w.isdigit() for w in words[1:]):
        return "something that is not an rdjax process connected to the coordinator's port"
    m, i = int(words[1]), int(words[2])
    if m != n:
        return f"process {i} was started with --num-processes {m}, process 0 with {n}"
    if i == 0 or i >= n:
        return f"a second process says it is process {i} of {n}" if i == 0 else \
            f"process id {i} is not in 1..{n - 1}"
    if i in peers:
        return f"two processes say they are process {i}"
    return None


def is_primary() -> bool:
    """Whether this is process 0 (the one that writes shared files); True on one process."""
    return jax.process_index() == 0


def agree(flag: bool) -> bool:
    """Process 0's value of ``flag`` on every process (``flag`` itself on one process): for
    decisions that must be the same everywhere (a collective or a barrier follows)."""
    if jax.process_count() == 1:
        return bool(flag)
    from jax.experimental import multihost_utils

    with _peers_failed("a decision"):
        return bool(multihost_utils.broadcast_one_to_all(np.int32(bool(flag))))


def barrier(what: str) -> None:
    """All processes wait here for each other (nothing on one process)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        with _peers_failed(what):
            multihost_utils.sync_global_devices(f"rdjax: {what}")


@contextlib.contextmanager
def _peers_failed(what: str):
    """A collective that fails (gloo: a peer's sockets closed: it died) as one line."""
    try:
        yield
    except (ValueError, RuntimeError) as e:  # jax raises both, with the gloo message
        if "gloo" not in str(e).lower():
            raise
        raise UserError(f"process {jax.process_index()} of {jax.process_count()}: another "
                        f"process failed ({what}): {str(e).splitlines()[0][:300]}") from None


@contextlib.contextmanager
def primary_lock(workdir, command: str):
    """The workdir lock (``rdjax.io.workdir_lock``), taken by process 0 only, for a command
    that has joined a cluster; every process fails with one line if process 0 cannot take it."""
    from rdjax.io import workdir_lock

    with contextlib.ExitStack() as stack:
        err = None
        if is_primary():
            try:
                stack.enter_context(workdir_lock(workdir, command))
            except UserError as e:
                err = e
        ok = agree(err is None)
        if err is not None:
            raise err
        if not ok:
            raise UserError(f"process 0 could not take the lock of {workdir} (see its error)")
        yield
