"""Closed-loop data sets under backstepping output feedback (paper section V).

``make_dataset(cfg, seed=..., workdir=...)`` samples ``n_lam`` reaction coefficients and
``n_ic`` initial conditions per coefficient (``rdjax.data.sampling``), simulates every pair in
closed loop under the backstepping output-feedback law (``rdjax.numerics.simulate``), splits
the coefficients into train / val / test and writes ``<workdir>/data`` (``rdjax.data.store``).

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
complete data set), and the chunks are removed.  Over several processes (``rdjax data
--distributed``) the devices are those of every process: each process saves the chunks of its
own devices, and process 0 alone, after a barrier, writes the split files and ``meta.json``;
the bytes are those of one process with as many devices (tests/cli/test_distributed.py).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np

import rdjax
from rdjax.config import Config, DataConfig, to_dict
from rdjax.data.chunks import chunk_inputs, chunk_path, fingerprint, load_chunk, remove_chunks
from rdjax.data.devices import (
    agree,
    barrier,
    is_primary,
    put_global,
    sharded_runner,
    usable_devices,
)
from rdjax.data.sampling import Samples, sample_inputs, sim_config
from rdjax.data.store import CONVERGED_TOL, FORMAT, IC_FAMILY, KIND, LAM_FAMILY, SPLITS
from rdjax.errors import UserError
from rdjax.io import atomic_save_npz, atomic_write_json, load_json, sha256_file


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
    sim_cfg = sim_config(dc)
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise UserError(f"seed must be a non-negative integer, got {seed!r}")
    seed = int(seed)
    root = Path(workdir) / "data"
    fp = fingerprint(cfg, seed)
    n_traj = dc.n_lam * dc.n_ic

    if not force:
        meta = _complete_meta(root, fp)
        if agree(meta is not None):  # process 0's finding, on every process
            if progress is not None:
                progress(n_traj, n_traj)
            if is_primary():
                remove_chunks(root)
            meta = meta or load_json(root / "meta.json")
            return _summary(meta, root, wall=time.perf_counter() - t_start, reused=True,
                            n_devices=0, chunks_reused=0, sim_rate=None)

    replaced = (root / "meta.json").exists()
    (root / "meta.json").unlink(missing_ok=True)  # from here on the directory is incomplete
    (root / "generation.json").unlink(missing_ok=True)
    s = sample_inputs(dc, key=jax.random.key(seed))
    n_chunks = -(-dc.n_lam // dc.chunk_lam)
    multi = jax.process_count() > 1
    missing = _missing_chunks(root, fp, dc, s, sim_cfg.n_samples + 1, n_chunks, multi=multi)
    barrier("chunk scan")  # every process has read the chunks before any is written
    lam_in = lambda i: min(dc.chunk_lam, dc.n_lam - i * dc.chunk_lam)  # real lam in chunk i
    n_new = sum(lam_in(i) for i in missing) * dc.n_ic
    report = (lambda done: progress(min(done, n_traj), n_traj)) if progress else (lambda d: None)
    report(n_traj - n_new)
    devs = usable_devices(devices)
    t_sim = time.perf_counter()
    _simulate_missing(missing, devs, sim_cfg, dc, s, root, fp, done=n_traj - n_new,
                      report=report)
    sim_wall = time.perf_counter() - t_sim
    stats = dict(n_devices=len(devs), chunks_reused=n_chunks - len(missing),
                 sim_rate=n_new / sim_wall if n_new else None)
    barrier("chunks written")
    if not is_primary():  # process 0 assembles the chunks every process wrote
        barrier("assembled")
        return _summary(load_json(root / "meta.json"), root, wall=time.perf_counter() - t_start,
                        reused=False, **stats)
    meta = _assemble(cfg, seed, fp, s, root, n_chunks=n_chunks, x=sim_cfg.x, t=sim_cfg.t)
    summary = _summary(meta, root, wall=time.perf_counter() - t_start, reused=False, **stats)
    summary["replaced"] = replaced
    gen = {k: summary[k] for k in ("wall_s", "trajectories_per_s", "sim_trajectories_per_s",
                                   "n_devices", "chunks_reused", "chunks_total")}
    gen.update(platform=devs[0].platform, devices=[str(d) for d in devs],
               processes=jax.process_count())
    atomic_write_json(root / "generation.json", gen)
    atomic_write_json(root / "meta.json", meta)  # last: marks the data set complete
    remove_chunks(root)
    barrier("assembled")
    return summary


def _missing_chunks(root: Path, fp: str, dc: DataConfig, s: Samples, n_t: int, n_chunks: int,
                    *, multi: bool) -> list[int]:
    """The chunks not yet on disk for this run; a stale or torn one is removed (on one
    process: with several, each process only reads)."""
    missing = []
    for i in range(n_chunks):
        path = chunk_path(root, i)
        if path.exists() and load_chunk(path, fp=fp, i=i, dc=dc, s=s, n_t=n_t) is not None:
            continue
        if path.exists() and not multi:
            path.unlink()  # stale (another config, seed or version) or torn: never reused
        missing.append(i)
    return missing


def _simulate_missing(missing, devs, sim_cfg, dc: DataConfig, s: Samples, root: Path, fp: str,
                      *, done: int, report) -> None:
    """Simulate the missing chunks ``len(devs)`` at a time (one chunk per device) and save
    each as it completes; ``report(done)`` after every group."""
    fn, sharding = sharded_runner(sim_cfg, devs)
    n_dev, x = len(devs), sim_cfg.x
    for g in range(0, len(missing), n_dev):
        group = missing[g : g + n_dev]
        slots = group + [group[-1]] * (n_dev - len(group))  # pad the last group
        inputs = [chunk_inputs(dc, s, x, i) for i in slots]
        lam_h = np.concatenate([a for a, _ in inputs])
        u0_h = np.concatenate([b for _, b in inputs])
        out = fn(put_global(lam_h, sharding), put_global(u0_h, sharding))
        # each addressable shard is exactly one chunk: this process saves its own (and
        # counts the whole group: the other processes save theirs)
        per_slot: dict[int, dict[str, np.ndarray]] = {}
        for name, arr in out.items():
            for shard in arr.addressable_shards:
                slot = (shard.index[0].start or 0) // dc.chunk_lam
                per_slot.setdefault(slot, {})[name] = np.asarray(shard.data)
        for slot, arrs in sorted(per_slot.items()):
            if slot < len(group):  # not a padding slot
                _save_chunk(root, fp, dc, s, group[slot], arrs,
                            lam_h[slot * dc.chunk_lam:(slot + 1) * dc.chunk_lam])
        done += sum(min(dc.chunk_lam, dc.n_lam - i * dc.chunk_lam) for i in group) * dc.n_ic
        report(done)


def _save_chunk(root: Path, fp: str, dc: DataConfig, s: Samples, i: int, arrs: dict,
                lam: np.ndarray) -> int:
    """Write chunk i (its padding cut off); returns the trajectories it holds."""
    lo = i * dc.chunk_lam
    n = min(dc.chunk_lam, dc.n_lam - lo)
    arrs = {k: v[:n] for k, v in arrs.items()}
    bad = [k for k, v in arrs.items() if not np.all(np.isfinite(v))]
    if bad:
        raise UserError(f"chunk {i} (lam ids {lo}..{lo + n - 1}) produced non-finite {bad}; "
                        f"nothing was written for it")
    atomic_save_npz(chunk_path(root, i), fingerprint=np.array(fp), chunk=np.array(i),
                    lam_start=np.array(lo), nu=s.nu[lo : lo + n], lam=lam[:n],
                    u0_coeffs=s.u0_coeffs[lo : lo + n], **arrs)
    return n * dc.n_ic


def _assemble(cfg: Config, seed: int, fp: str, s: Samples, root: Path, *, n_chunks: int, x, t):
    """Per-split files from the chunks; returns meta (not yet written)."""
    dc = cfg.data
    n_t = len(t)
    chunks = []
    for i in range(n_chunks):
        z = load_chunk(chunk_path(root, i), fp=fp, i=i, dc=dc, s=s, n_t=n_t)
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
        "lam_family": (f"lam from the rows of {dc.lam_file} (sha256 "
                       f"{sha256_file(dc.lam_file)})" if dc.lam_file else LAM_FAMILY),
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
