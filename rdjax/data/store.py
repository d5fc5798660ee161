"""The data set on disk: ``<workdir>/data`` and its loader.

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

``load_split(workdir, cfg, split)`` reads one split back as a ``TrajectorySet``, after checking
it against the asking config and the file against its recorded sha256.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import NamedTuple

import numpy as np

from rdjax.config import Config, check_matches, to_dict
from rdjax.errors import UserError
from rdjax.io import load_json, load_npz, sha256_file

FORMAT = 1


KIND = "rdjax.data"


SPLITS = ("train", "val", "test")


CONVERGED_TOL = 1e-4  # ||u(T)|| at or below: converged (the Table 1 target; rdjax.eval.metrics)


MATCH_KEYS = (
    "nx",
    "n_cheb",
    "T",
    "dt_sample",
    "nu_min",
    "nu_max",
    "amplitude",
    "lam_file",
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
    # a field added after the data set was written has its default's meaning there
    stored = {"lam_file": "", **stored}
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
