"""Closed-loop data sets under backstepping output feedback (paper section V, DESIGN.md section 5).

``make_dataset(cfg, seed=..., workdir=...)`` samples ``n_lam`` reaction coefficients and
``n_ic`` initial conditions per coefficient, simulates every pair in closed loop under the
backstepping output-feedback law (``rdjax.simulate.simulate_batch``), splits the coefficients
into train / val / test and writes ``<workdir>/data``.  ``load_split(workdir, cfg, split)``
reads one split back as a ``TrajectorySet``, after checking it against the asking config.

Sampling (all from ``jax.random.key(seed)``, split into one key per purpose)::

    nu_l  ~ U[nu_min, nu_max],            lam_l(x) = amplitude cos(nu_l arccos x)
    a_lik ~ N(0, 1) / k**ic_decay,        u0_li(x) = sum_{k=1..ic_modes} a_lik sin(k pi x)
    a_li  <- a_li * r_li / ||u0_li||,     r_li ~ U[ic_norm_min, ic_norm_max]
    split:  a random permutation of the lam ids, cut at the fractions ``split``

with ||u0|| = sqrt(int_0^1 u0^2) = sqrt(sum_k a_k^2 / 2) (exact for the sine series; the
trapezoid rule on the nx grid gives the same for ic_modes < nx - 1).  Everything is drawn up
front for all lam, so the data do not depend on how the work is chunked or sharded.

Work layout.  The lam ids are cut into chunks of ``chunk_lam`` (the last one padded with copies
of its last lam); each chunk is simulated on one device, and the chunks are dealt to all
visible devices with ``jax.sharding``: one jitted call simulates ``n_devices`` chunks, its
inputs sharded over the lam axis so that each device holds exactly one chunk.  The program each
device runs therefore has the same shapes whatever the device count, which is what makes the
stored bytes identical on one device and on many (XLA's results depend, at the 1e-13 level, on
the batch shape, so "pad the chunk to a multiple of the device count" would not be).  Each
chunk is saved as it completes, stamped with a fingerprint of (format, versions, platform,
seed, data config); a rerun reuses only chunks with the expected fingerprint and regenerates
the rest, so a killed run resumes and never mixes chunks of two configs or seeds.  When every
chunk exists the per-split files are written, then ``meta.json`` (last: its presence marks a
complete data set), and the chunks are removed.

Files under ``<workdir>/data``::

    train.npz, val.npz, test.npz   one split each (float64):
        x (nx,), t (n_t,)                            grid and sample times t_k = k dt_sample
        lam_ids (Ls,)                                the split's lam ids, ascending
        lam (Ls, nx), nu_lam (Ls,), k1 (Ls, nx), g1 (Ls, nx)   per lam
        lam_id (N,), ic_id (N,)                      per trajectory (ordered by lam id, ic id)
        p (N, n_t), U (N, n_t)                       p(t_k) = u_x(0,t_k), U(t_k)
        nu (N,), u0_coeffs (N, ic_modes), l2T (N,) = ||u(.,T)||, maxU (N,) = max_k |U(t_k)|
    meta.json        resolved config, seed, split (lam ids), versions, sha256 of each file,
                     summary statistics (deterministic: same seed -> same bytes)
    generation.json  how this copy was made (devices, wall time): not part of the data
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import os
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import rdjax
from rdjax.config import Config, DataConfig, check_matches, to_dict
from rdjax.errors import UserError
from rdjax.io import atomic_save_npz, atomic_write_json, load_json, load_npz, sha256_file
from rdjax.lam import chebyshev_lam, sine_series
from rdjax.simulate import BACKSTEPPING, SimConfig, simulate_batch

FORMAT = 1
KIND = "rdjax.data"
SPLITS = ("train", "val", "test")
CONVERGED_TOL = 1e-4  # ||u(T)|| below which a trajectory counts as stabilised

# DataConfig fields that define the data (checked by the loader); chunk_lam only sets the
# per-device batch and is not checked.
MATCH_KEYS = (
    "nx",
    "n_cheb",
    "T",
    "dt_sample",
    "nu_min",
    "nu_max",
    "amplitude",
    "n_lam",
    "n_ic",
    "ic_modes",
    "ic_decay",
    "ic_norm_min",
    "ic_norm_max",
    "split",
)

IC_FAMILY = (
    "u0 = sum_{k=1..ic_modes} a_k sin(k pi x), a_k ~ N(0,1)/k**ic_decay, rescaled so that "
    "||u0||_L2 = sqrt(sum a_k^2 / 2) ~ U[ic_norm_min, ic_norm_max]"
)
LAM_FAMILY = "lam = amplitude * cos(nu arccos x), nu ~ U[nu_min, nu_max]"

_PER_LAM = ("lam", "nu_lam", "k1", "g1")
_PER_TRAJ = ("lam_id", "ic_id", "p", "U", "nu", "u0_coeffs", "l2T", "maxU")
_SPLIT_ARRAYS = ("x", "t", "lam_ids", *_PER_LAM, *_PER_TRAJ)
_CHUNK_ARRAYS = ("fingerprint", "chunk", "lam_start", "nu", "lam", "k1", "g1", "u0_coeffs",
                 "U", "p", "l2T", "maxU")


class TrajectorySet(NamedTuple):
    """One split, one row per trajectory (float64 unless noted)."""

    lam: np.ndarray  # (N, nx) lam of each trajectory on the nx grid
    p: np.ndarray  # (N, n_t) u_x(0, t_k)
    U: np.ndarray  # (N, n_t) control U(t_k)
    t: np.ndarray  # (n_t,) t_k = k dt_sample, k = 0..T/dt_sample
    x: np.ndarray  # (nx,)
    nu: np.ndarray  # (N,)
    u0_coeffs: np.ndarray  # (N, ic_modes) u0 = sum_k a_k sin(k pi x)  (initial_condition)
    lam_id: np.ndarray  # (N,) int64 global lam id
    k1: np.ndarray  # (N, nx) k(1, y)
    g1: np.ndarray  # (N, nx) -g(x, 0)
    l2T: np.ndarray  # (N,) ||u(., T)||
    ic_id: np.ndarray  # (N,) int64 index of the initial condition within its lam
    maxU: np.ndarray  # (N,) max_k |U(t_k)|


class Samples(NamedTuple):
    """The random inputs of a data set (numpy, float64)."""

    nu: np.ndarray  # (n_lam,)
    u0_coeffs: np.ndarray  # (n_lam, n_ic, ic_modes)
    split: dict[str, np.ndarray]  # split name -> ascending lam ids


# ----------------------------------------------------------------------------- sampling


def validate(dc: DataConfig) -> SimConfig:
    """Check a DataConfig; return the simulator config it implies (UserError if invalid)."""
    if not (isinstance(dc.n_lam, int) and dc.n_lam >= 1):
        raise UserError(f"data.n_lam must be an integer >= 1, got {dc.n_lam!r}")
    if not (isinstance(dc.n_ic, int) and dc.n_ic >= 1):
        raise UserError(f"data.n_ic must be an integer >= 1, got {dc.n_ic!r}")
    if not (isinstance(dc.chunk_lam, int) and dc.chunk_lam >= 1):
        raise UserError(f"data.chunk_lam must be an integer >= 1, got {dc.chunk_lam!r}")
    if not (isinstance(dc.ic_modes, int) and 1 <= dc.ic_modes < dc.nx - 1):
        raise UserError(f"data.ic_modes must be an integer in [1, nx-2], got {dc.ic_modes!r}")
    for name in ("nu_min", "nu_max", "amplitude", "ic_decay", "ic_norm_min", "ic_norm_max"):
        if not math.isfinite(getattr(dc, name)):
            raise UserError(f"data.{name} must be finite, got {getattr(dc, name)!r}")
    if dc.nu_min > dc.nu_max:
        raise UserError(f"data.nu_min={dc.nu_min} exceeds data.nu_max={dc.nu_max}")
    if not (0 < dc.ic_norm_min <= dc.ic_norm_max):
        raise UserError(
            f"need 0 < ic_norm_min <= ic_norm_max, got {dc.ic_norm_min}, {dc.ic_norm_max}"
        )
    fr = tuple(dc.split)
    if len(fr) != 3 or not all(math.isfinite(f) and f >= 0 for f in fr) or fr[0] <= 0:
        raise UserError(f"data.split must be 3 fractions >= 0 (train > 0), got {fr!r}")
    if abs(sum(fr) - 1.0) > 1e-9:
        raise UserError(f"data.split fractions must sum to 1, got {fr!r} (sum {sum(fr)})")
    return sim_config(dc)


def sim_config(dc: DataConfig, *, T: float | None = None, control_every: int = 1) -> SimConfig:
    """The simulator config of a data config: its grid, resolution and sample period, over
    its horizon or ``T``, with the sampled controller stepping every ``control_every``
    samples (UserError if the combination is invalid)."""
    try:
        return SimConfig(nx=dc.nx, n_cheb=dc.n_cheb, T=dc.T if T is None else T,
                         dt_sample=dc.dt_sample, control_every=control_every)
    except ValueError as e:  # name the data config only where it alone is at fault
        raise UserError(str(e) if (T, control_every) != (None, 1) else f"data config: {e}") \
            from None


def split_counts(n_lam: int, fractions) -> tuple[int, int, int]:
    """(n_train, n_val, n_test): val and test rounded, at least 1 each when their fraction is
    positive and n_lam allows it; train gets the rest."""
    _, fv, ft = fractions
    n_val = int(round(fv * n_lam))
    n_test = int(round(ft * n_lam))
    if fv > 0 and n_val == 0 and n_lam - n_test >= 2:
        n_val = 1
    if ft > 0 and n_test == 0 and n_lam - n_val >= 2:
        n_test = 1
    n_train = n_lam - n_val - n_test
    if n_train < 1:
        raise UserError(f"data.n_lam={n_lam} is too small for the split {tuple(fractions)}")
    return n_train, n_val, n_test


def sample_inputs(dc: DataConfig, *, key: jax.Array) -> Samples:
    """Draw nu, the initial-condition coefficients and the split from ``key`` (module doc)."""
    k_nu, k_dir, k_norm, k_split = jax.random.split(key, 4)
    f64 = jnp.float64
    # on the CPU backend whatever the default device, so the inputs are the same everywhere
    with jax.default_device(jax.devices("cpu")[0]):
        nu = jax.random.uniform(k_nu, (dc.n_lam,), f64, dc.nu_min, dc.nu_max)
        k = jnp.arange(1, dc.ic_modes + 1, dtype=f64)
        a = jax.random.normal(k_dir, (dc.n_lam, dc.n_ic, dc.ic_modes), f64) / k**dc.ic_decay
        r = jax.random.uniform(k_norm, (dc.n_lam, dc.n_ic), f64, dc.ic_norm_min, dc.ic_norm_max)
        a = a * (r / jnp.sqrt(0.5 * jnp.sum(a * a, axis=-1)))[..., None]
        perm = np.asarray(jax.random.permutation(k_split, dc.n_lam))
    n_tr, n_va, _ = split_counts(dc.n_lam, dc.split)
    cuts = {"train": perm[:n_tr], "val": perm[n_tr : n_tr + n_va], "test": perm[n_tr + n_va :]}
    split = {s: np.sort(v).astype(np.int64) for s, v in cuts.items()}
    return Samples(nu=np.asarray(nu), u0_coeffs=np.asarray(a), split=split)


def initial_condition(u0_coeffs, x) -> np.ndarray:
    """u0 on the grid x from stored coefficients (..., K), ends set to exactly 0: the initial
    state the data set was simulated from."""
    u0 = np.array(sine_series(np.asarray(u0_coeffs), np.asarray(x)))
    u0[..., 0] = 0.0
    u0[..., -1] = 0.0
    return u0


# ----------------------------------------------------------------------------- simulation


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
def _runner(cfg: SimConfig, devices: tuple):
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


def _put(host: np.ndarray, sharding) -> jax.Array:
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


def _usable_devices(devices) -> tuple:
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


# ----------------------------------------------------------------------------- chunks


def fingerprint(cfg: Config, seed: int) -> str:
    """Identity of the bytes a run produces: chunks and data sets are reused only on a match."""
    ident = {
        "format": FORMAT,
        "rdjax": rdjax.__version__,
        "jax": jax.__version__,
        "platform": jax.devices()[0].platform,
        "seed": int(seed),
        "data": to_dict(cfg.data),
    }
    return hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()


def _chunk_path(root: Path, i: int) -> Path:
    return root / "chunks" / f"chunk_{i:05d}.npz"


def _chunk_inputs(dc: DataConfig, s: Samples, x: np.ndarray, i: int):
    """lam (c, nx), u0 (c, n_ic, nx) of chunk i, padded to chunk_lam with its last lam."""
    c = dc.chunk_lam
    ids = np.arange(i * c, min((i + 1) * c, dc.n_lam))
    ids = np.concatenate([ids, np.full(c - len(ids), ids[-1])])
    lam = np.asarray(chebyshev_lam(s.nu[ids], x, dc.amplitude))
    return lam, initial_condition(s.u0_coeffs[ids], x)


def _load_chunk(path: Path, *, fp: str, i: int, dc: DataConfig, s: Samples, n_t: int):
    """The chunk's arrays if it is complete and belongs to this run, else None."""
    try:
        z = load_npz(path, required=_CHUNK_ARRAYS)
    except UserError:
        return None
    lo = i * dc.chunk_lam
    n = min(dc.chunk_lam, dc.n_lam - lo)
    ok = (
        str(z["fingerprint"]) == fp
        and int(z["chunk"]) == i
        and int(z["lam_start"]) == lo
        and z["U"].shape == (n, dc.n_ic, n_t)
        and z["p"].shape == (n, dc.n_ic, n_t)
        and z["k1"].shape == (n, dc.nx)
        and np.array_equal(z["nu"], s.nu[lo : lo + n])
        and np.array_equal(z["u0_coeffs"], s.u0_coeffs[lo : lo + n])
    )
    return z if ok else None


# ----------------------------------------------------------------------------- public API


def make_dataset(
    cfg: Config,
    *,
    seed: int,
    workdir: str | os.PathLike,
    progress: Callable[[int, int], Any] | None = None,
    force: bool = False,
    devices=None,
) -> dict:
    """Generate (or resume, or confirm) the data set of ``cfg.data`` under ``<workdir>/data``.

    ``progress(done, total)`` is called with trajectory counts as chunks complete.  An existing
    complete data set with the same fingerprint is verified and kept unless ``force``.
    ``devices`` defaults to all visible JAX devices.  Returns a summary dict (``summary_lines``
    formats it)."""
    t_start = time.perf_counter()
    dc = cfg.data
    sim_cfg = validate(dc)
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise UserError(f"seed must be a non-negative integer, got {seed!r}")
    seed = int(seed)
    root = Path(workdir) / "data"
    fp = fingerprint(cfg, seed)
    n_traj = dc.n_lam * dc.n_ic

    if not force:
        meta = _complete_meta(root, fp)
        if meta is not None:
            if progress is not None:
                progress(n_traj, n_traj)
            _remove_chunks(root)
            return _summary(meta, root, wall=time.perf_counter() - t_start, reused=True,
                            n_devices=0, chunks_reused=0, sim_rate=None)

    replaced = (root / "meta.json").exists()
    (root / "meta.json").unlink(missing_ok=True)  # from here on the directory is incomplete
    (root / "generation.json").unlink(missing_ok=True)
    s = sample_inputs(dc, key=jax.random.key(seed))
    x = sim_cfg.x
    n_t = sim_cfg.n_samples + 1
    n_chunks = -(-dc.n_lam // dc.chunk_lam)
    multi = jax.process_count() > 1

    # which chunks are already there (and belong to this run)
    missing = []
    for i in range(n_chunks):
        path = _chunk_path(root, i)
        if path.exists() and _load_chunk(path, fp=fp, i=i, dc=dc, s=s, n_t=n_t) is not None:
            continue
        if path.exists() and not multi:
            path.unlink()  # stale (another config, seed or version) or torn: never reused
        missing.append(i)
    if multi:  # pragma: no cover - needs several processes
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices("rdjax.data: chunk scan")
    c = dc.chunk_lam
    lam_in = lambda i: min(c, dc.n_lam - i * c)  # real lam in chunk i
    n_new = sum(lam_in(i) for i in missing) * dc.n_ic
    done = n_traj - n_new
    if progress is not None:
        progress(done, n_traj)

    devs = _usable_devices(devices)
    fn, sharding = _runner(sim_cfg, devs)
    n_dev = len(devs)
    t_sim = time.perf_counter()
    for g in range(0, len(missing), n_dev):
        group = missing[g : g + n_dev]
        slots = group + [group[-1]] * (n_dev - len(group))  # pad the last group
        inputs = [_chunk_inputs(dc, s, x, i) for i in slots]
        lam_h = np.concatenate([a for a, _ in inputs])
        u0_h = np.concatenate([b for _, b in inputs])
        out = fn(_put(lam_h, sharding), _put(u0_h, sharding))
        # each addressable shard is exactly one chunk: this process saves its own
        per_slot: dict[int, dict[str, np.ndarray]] = {}
        for name, arr in out.items():
            for shard in arr.addressable_shards:
                slot = (shard.index[0].start or 0) // c
                per_slot.setdefault(slot, {})[name] = np.asarray(shard.data)
        for slot, arrs in sorted(per_slot.items()):
            if slot >= len(group):
                continue  # padding slot
            i = group[slot]
            lo, n = i * c, lam_in(i)
            arrs = {k: v[:n] for k, v in arrs.items()}
            bad = [k for k, v in arrs.items() if not np.all(np.isfinite(v))]
            if bad:
                raise UserError(
                    f"chunk {i} (lam ids {lo}..{lo + n - 1}) produced non-finite {bad}; "
                    f"nothing was written for it"
                )
            atomic_save_npz(
                _chunk_path(root, i),
                fingerprint=np.array(fp),
                chunk=np.array(i),
                lam_start=np.array(lo),
                nu=s.nu[lo : lo + n],
                lam=lam_h[slot * c : slot * c + n],
                u0_coeffs=s.u0_coeffs[lo : lo + n],
                **arrs,
            )
            done += n * dc.n_ic
        if progress is not None:
            progress(min(done, n_traj), n_traj)
    sim_wall = time.perf_counter() - t_sim

    if multi:  # pragma: no cover - needs several processes
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices("rdjax.data: chunks written")
        if jax.process_index() != 0:
            multihost_utils.sync_global_devices("rdjax.data: assembled")
            meta = load_json(root / "meta.json")
            return _summary(meta, root, wall=time.perf_counter() - t_start, reused=False,
                            n_devices=n_dev, chunks_reused=n_chunks - len(missing),
                            sim_rate=n_new / sim_wall if n_new else None)

    meta = _assemble(cfg, seed, fp, s, root, n_chunks=n_chunks, x=x, t=sim_cfg.t)
    wall = time.perf_counter() - t_start
    summary = _summary(meta, root, wall=wall, reused=False, n_devices=n_dev,
                       chunks_reused=n_chunks - len(missing),
                       sim_rate=n_new / sim_wall if n_new else None)
    summary["replaced"] = replaced
    gen = {k: summary[k] for k in ("wall_s", "trajectories_per_s", "sim_trajectories_per_s",
                                   "n_devices", "chunks_reused", "chunks_total")}
    gen.update(platform=devs[0].platform, devices=[str(d) for d in devs],
               processes=jax.process_count())
    atomic_write_json(root / "generation.json", gen)
    atomic_write_json(root / "meta.json", meta)  # last: marks the data set complete
    _remove_chunks(root)
    if multi:  # pragma: no cover
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices("rdjax.data: assembled")
    return summary


def _assemble(cfg: Config, seed: int, fp: str, s: Samples, root: Path, *, n_chunks: int, x, t):
    """Per-split files from the chunks; returns meta (not yet written)."""
    dc = cfg.data
    n_t = len(t)
    chunks = []
    for i in range(n_chunks):
        z = _load_chunk(_chunk_path(root, i), fp=fp, i=i, dc=dc, s=s, n_t=n_t)
        if z is None:
            raise UserError(f"chunk {i} of {root} vanished or changed while assembling; rerun")
        chunks.append(z)
    per_lam = {k: np.concatenate([z[k] for z in chunks]) for k in ("lam", "nu", "k1", "g1")}
    per_ic = {k: np.concatenate([z[k] for z in chunks])
              for k in ("U", "p", "l2T", "maxU", "u0_coeffs")}
    del chunks
    files = {}
    for name in SPLITS:
        ids = s.split[name]
        M = dc.n_ic
        arrays = dict(
            x=np.asarray(x, np.float64),
            t=np.asarray(t, np.float64),
            lam_ids=ids,
            lam=per_lam["lam"][ids],
            nu_lam=per_lam["nu"][ids],
            k1=per_lam["k1"][ids],
            g1=per_lam["g1"][ids],
            lam_id=np.repeat(ids, M),
            ic_id=np.tile(np.arange(M, dtype=np.int64), len(ids)),
            p=per_ic["p"][ids].reshape(-1, n_t),
            U=per_ic["U"][ids].reshape(-1, n_t),
            nu=np.repeat(per_lam["nu"][ids], M),
            u0_coeffs=per_ic["u0_coeffs"][ids].reshape(-1, dc.ic_modes),
            l2T=per_ic["l2T"][ids].reshape(-1),
            maxU=per_ic["maxU"][ids].reshape(-1),
        )
        path = root / f"{name}.npz"
        atomic_save_npz(path, **arrays)
        files[name] = {
            "name": path.name,
            "sha256": sha256_file(path),
            "bytes": path.stat().st_size,
            "n_lam": int(len(ids)),
            "n_trajectories": int(len(ids) * M),
        }
        del arrays
    l2T, maxU = per_ic["l2T"], per_ic["maxU"]
    return {
        "kind": KIND,
        "format": FORMAT,
        "fingerprint": fp,
        "rdjax_version": rdjax.__version__,
        "jax_version": jax.__version__,
        "platform": jax.devices()[0].platform,
        "seed": seed,
        "config": to_dict(cfg),
        "lam_family": LAM_FAMILY,
        "ic_family": IC_FAMILY,
        "controller": "backstepping output feedback (rdjax.simulate.BACKSTEPPING)",
        "split": {name: s.split[name].tolist() for name in SPLITS},
        "files": files,
        "stats": {
            "n_lam": dc.n_lam,
            "n_ic": dc.n_ic,
            "n_trajectories": dc.n_lam * dc.n_ic,
            "n_t": n_t,
            "max_abs_U": float(np.max(maxU)),
            "max_l2T": float(np.max(l2T)),
            "frac_l2T_le_1e-4": float(np.mean(l2T <= CONVERGED_TOL)),
        },
    }


def _remove_chunks(root: Path) -> None:
    """Remove the chunks and any temporary files a killed writer left (rdjax.io names them
    ``.<name>.<random>.tmp``)."""
    d = root / "chunks"
    if d.is_dir():
        for pattern in ("chunk_*.npz", ".chunk_*.tmp"):
            for f in d.glob(pattern):
                f.unlink(missing_ok=True)
        try:
            d.rmdir()
        except OSError:
            pass
    for name in (*(f"{s}.npz" for s in SPLITS), "meta.json", "generation.json"):
        for f in root.glob(f".{name}.*.tmp"):
            f.unlink(missing_ok=True)


def _complete_meta(root: Path, fp: str) -> dict | None:
    """meta.json of a complete, intact data set with fingerprint fp, else None."""
    path = root / "meta.json"
    if not path.is_file():
        return None
    try:
        meta = load_json(path)
        if meta.get("kind") != KIND or meta.get("fingerprint") != fp:
            return None
        for entry in meta["files"].values():
            f = root / entry["name"]
            if not f.is_file() or sha256_file(f) != entry["sha256"]:
                return None
    except (UserError, KeyError, TypeError, AttributeError):
        return None
    return meta


def _summary(meta, root, *, wall, reused, n_devices, chunks_reused, sim_rate) -> dict:
    st = meta["stats"]
    dc = meta["config"]["data"]
    n = st["n_trajectories"]
    return {
        "path": str(root),
        "seed": meta["seed"],
        "reused": reused,
        "replaced": False,
        "n_trajectories": n,
        "n_lam": st["n_lam"],
        "n_ic": st["n_ic"],
        "splits": {k: v["n_trajectories"] for k, v in meta["files"].items()},
        "wall_s": wall,
        "trajectories_per_s": n / wall if wall > 0 else float("inf"),
        "sim_trajectories_per_s": sim_rate,
        "n_devices": n_devices,
        "chunks_total": -(-dc["n_lam"] // dc["chunk_lam"]),
        "chunks_reused": chunks_reused,
        "max_abs_U": st["max_abs_U"],
        "max_l2T": st["max_l2T"],
        "frac_l2T_le_1e-4": st["frac_l2T_le_1e-4"],
    }


def summary_lines(summary: dict) -> list[str]:
    """Human-readable summary of ``make_dataset``'s result (printed by the CLI)."""
    s = summary
    head = f"{s['n_trajectories']} trajectories ({s['n_lam']} lam x {s['n_ic']} u0) in {s['path']}"
    if s["reused"]:
        timing = f"already complete and intact (checked in {s['wall_s']:.1f} s); nothing to do"
    else:
        timing = (f"wall {s['wall_s']:.1f} s, {s['trajectories_per_s']:.0f} trajectories/s "
                  f"on {s['n_devices']} device(s)")
        if s["chunks_reused"]:
            timing += f", {s['chunks_reused']} of {s['chunks_total']} chunks resumed"
    lines = [head, timing]
    if s.get("replaced"):
        lines.append("replaced the data set that was there (other config, seed or version, "
                     "or damaged, or --force)")
    return lines + [
        f"max|U| = {s['max_abs_U']:.4g}; ||u(T)|| <= 1e-4 for "
        f"{100 * s['frac_l2T_le_1e-4']:.2f}% of trajectories (max ||u(T)|| = {s['max_l2T']:.3g})",
        "split by lam: " + ", ".join(f"{k} {v}" for k, v in s["splits"].items()),
    ]


def load_meta(workdir: str | os.PathLike) -> dict:
    """meta.json of a complete data set (UserError if there is none)."""
    root = Path(workdir) / "data"
    path = root / "meta.json"
    if not path.is_file():
        hint = " (an interrupted run left chunks: rerun to resume)" if (root / "chunks").is_dir() \
            else ""
        raise UserError(
            f"no complete data set in {root}{hint}; run `rdjax data --config <name> "
            f"--workdir {workdir}`"
        )
    meta = load_json(path)
    if not isinstance(meta, dict) or meta.get("kind") != KIND:
        raise UserError(f"{path} is not an rdjax data set description")
    if meta.get("format") != FORMAT:
        raise UserError(f"{path} has data format {meta.get('format')!r}; this rdjax reads "
                        f"format {FORMAT}: regenerate it")
    return meta


def load_split(
    workdir: str | os.PathLike, cfg: Config, split: str, *, seed: int | None = None
) -> TrajectorySet:
    """One split (``train``, ``val`` or ``test``) of the data set in ``<workdir>/data``.

    Checks the stored data config against ``cfg.data`` (grid, resolution, horizon, sample
    period, lam and u0 families, sizes, split) and the file's sha256 against meta.json; with
    ``seed`` also the generating seed.  Any mismatch, missing or corrupt file: UserError."""
    if split not in SPLITS:
        raise UserError(f"unknown split {split!r}; choose one of {list(SPLITS)}")
    root = Path(workdir) / "data"
    meta = load_meta(workdir)
    try:
        stored = meta["config"]["data"]
        entry = meta["files"][split]
        name, digest = entry["name"], entry["sha256"]
        split_ids = np.asarray(meta["split"][split], dtype=np.int64)
    except (KeyError, TypeError):
        raise UserError(f"{root / 'meta.json'} is incomplete (no entry for {split!r})") from None
    check_matches(stored, to_dict(cfg.data), what=f"the data set in {root}", keys=MATCH_KEYS)
    if seed is not None and meta.get("seed") != seed:
        raise UserError(f"the data set in {root} was made with seed {meta.get('seed')}, "
                        f"not {seed}; regenerate it with --seed {seed}")
    path = root / name
    if not path.is_file():
        raise UserError(f"data file missing: {path}; regenerate with `rdjax data`")
    if sha256_file(path) != digest:
        raise UserError(
            f"{path} is corrupt or was modified (its sha256 differs from meta.json); "
            f"regenerate with `rdjax data --force`"
        )
    z = load_npz(path, required=_SPLIT_ARRAYS)
    dc = cfg.data
    n_t = int(round(dc.T / dc.dt_sample)) + 1
    N = len(split_ids) * dc.n_ic
    shapes = {
        "x": (dc.nx,), "t": (n_t,), "lam_ids": (len(split_ids),),
        "lam": (len(split_ids), dc.nx), "k1": (len(split_ids), dc.nx),
        "p": (N, n_t), "U": (N, n_t), "u0_coeffs": (N, dc.ic_modes), "lam_id": (N,),
    }
    for k, shp in shapes.items():
        if z[k].shape != shp:
            raise UserError(f"{path}: array {k} has shape {z[k].shape}, expected {shp}")
    if not np.array_equal(z["lam_ids"], split_ids):
        raise UserError(f"{path} holds other lam ids than meta.json's {split} split")
    row = np.searchsorted(z["lam_ids"], z["lam_id"])
    return TrajectorySet(
        lam=z["lam"][row],
        p=z["p"],
        U=z["U"],
        t=z["t"],
        x=z["x"],
        nu=z["nu"],
        u0_coeffs=z["u0_coeffs"],
        lam_id=z["lam_id"],
        k1=z["k1"][row],
        g1=z["g1"][row],
        l2T=z["l2T"],
        ic_id=z["ic_id"],
        maxU=z["maxU"],
    )
